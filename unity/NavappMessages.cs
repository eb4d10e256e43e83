// Message classes of navapp's Unity stream (schema 1), read with JsonUtility.FromJson<T>.
// They mirror navapp/streams/unity.py field by field; tests/test_streams.py checks the names.
// Poses are already in Unity's frame (left-handed, y up, metres): use them as they come.
using System;
using UnityEngine;

namespace Navapp
{
    /// Every line starts with these two fields: parse them first to pick the class.
    [Serializable]
    public class MessageHeader
    {
        public string type;
        public int schema;
    }

    /// A body in the tracker (world) frame; position and rotation mean nothing unless tracked.
    [Serializable]
    public class BodyPose
    {
        public string name;
        public bool tracked;
        public Vector3 position;
        public Quaternion rotation;
        public float sigma_mm;
        public float sigma_deg;
        public int tags;
        public int cameras;
    }

    /// A pose in the head frame (the coil, filtered like the stimulation point).
    [Serializable]
    public class RelativePose
    {
        public bool tracked;
        public Vector3 position;
        public Quaternion rotation;
        public float sigma_mm;
        public float sigma_deg;
    }

    /// The registration (MRI to head) as Unity's position, rotation and localScale.
    [Serializable]
    public class ScaledPose
    {
        public Vector3 position;
        public Quaternion rotation;
        public Vector3 scale;
    }

    /// Where the coil axis meets the cortex, in the head frame.
    [Serializable]
    public class Stimulation
    {
        public bool valid;
        public bool hit;
        public Vector3 point;
        public Vector3 normal;
        public float coil_to_cortex_mm;
        public float coil_to_scalp_mm;
        public float sigma_mm;
    }

    /// A target in the head frame: cortex point, desired coil axis and handle, normal.
    [Serializable]
    public class TargetInfo
    {
        public string id;
        public string name;
        public string source;
        public Vector3 point;
        public Vector3 axis;
        public Vector3 handle;
        public Vector3 normal;
    }

    /// Errors of the coil against the active target (millimetres, degrees).
    [Serializable]
    public class Guidance
    {
        public bool valid;
        public float distance_mm;
        public float tilt_deg;
        public float handle_deg;
        public float gap_mm;
        public float coil_offset_mm;
        public bool hit;
    }

    [Serializable]
    public class HelloMessage
    {
        public string type;
        public int schema;
        public string app;
        public string version;
        public string units;
        public string frame;
        public float max_hz;
        public bool auth_required;
        public string[] bodies;
        public string[] commands;
    }

    /// One tracking update.
    [Serializable]
    public class PoseMessage
    {
        public string type;
        public int schema;
        public int seq;
        public int frame;
        public double timestamp_s;
        public double time_unix;
        public float latency_ms;
        public BodyPose head;
        public BodyPose coil;
        public RelativePose coil_in_head;
        public ScaledPose mri_in_head;
        public Stimulation stim;
        public bool has_target;
        public TargetInfo target;
        public Guidance guidance;
        public bool on_target;
    }

    [Serializable]
    public class TargetsMessage
    {
        public string type;
        public int schema;
        public string active;
        public TargetInfo[] targets;
    }

    [Serializable]
    public class PulseMessage
    {
        public string type;
        public int schema;
        public int seq;
        public double time_s;
        public double time_unix;
        public string label;
        public bool on_target;
        public RelativePose coil_in_head;
        public Stimulation stim;
        public bool has_target;
        public TargetInfo target;
        public Guidance guidance;
    }

    [Serializable]
    public class AckMessage
    {
        public string type;
        public int schema;
        public string command;
        public string @ref;
        public string detail;
    }

    [Serializable]
    public class ErrorMessage
    {
        public string type;
        public int schema;
        public string error;
        public string command;
        public string @ref;
        public string line;
    }

    /// A mesh exported by `python -m navapp.streams.export` (already in Unity axes).
    [Serializable]
    public class MeshFile
    {
        public string name;
        public string frame;
        public float[] vertices;
        public int[] triangles;
    }

    /// A command line to navapp; JsonUtility writes every field, navapp ignores unused ones.
    /// command: "set_target" (id; "" clears), "log_pulse" (label), "set_rate" (hz), "auth" (token).
    [Serializable]
    public class Command
    {
        public string command;
        public string @ref;
        public string id;
        public string label;
        public float hz;
        public string token;
    }
}
