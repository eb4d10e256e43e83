"""The app service: ``NavApp`` and its steps, with no web server and no 3D scene.

``app.py`` (state, targets, registration, pulses, recording, status; the capture and
tracking tasks), ``mailbox.py`` (latest-value hand-offs), ``calibrate.py`` (calibration
steps on the live frames), ``devices.py`` (browser cameras), ``views.py`` (overlays drawn
on camera images), ``latency.py``, ``errors.py``, ``loop_thread.py`` (the app in a thread,
for tests and benchmarks).
"""
