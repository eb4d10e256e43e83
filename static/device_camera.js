// The device camera as WebGL sees it: OpenCV's pinhole (x right, y down, looking along
// +z; pixel centres at integer coordinates, so the image spans [-0.5, W - 0.5]) turned
// into the view and projection matrices of a GL camera (x right, y up, looking along -z),
// so that a head-frame point lands on the very pixel OpenCV's project_points gives it
// (without lens distortion). Matrices are 4x4, column-major, as three.js' Matrix4.elements.

// OpenCV camera -> GL camera: y and z flip.
const CV_TO_GL = [1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1];

// Row-major nested 4x4 (the server's T_a_b) as column-major.
export function columnMajor(T) {
  const out = new Array(16);
  for (let r = 0; r < 4; r++) for (let c = 0; c < 4; c++) out[c * 4 + r] = T[r][c];
  return out;
}

export function multiply(a, b) {
  const out = new Array(16).fill(0);
  for (let r = 0; r < 4; r++) {
    for (let c = 0; c < 4; c++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      out[c * 4 + r] = s;
    }
  }
  return out;
}

// The GL view matrix (head -> GL camera) of a device pose T_cam_head (OpenCV camera).
export function viewMatrix(T_cam_head) {
  return multiply(CV_TO_GL, columnMajor(T_cam_head));
}

// The GL projection of K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] for a width x height image:
// NDC x = 2 (u + 0.5) / W - 1 and NDC y = 1 - 2 (v + 0.5) / H, depth in [near, far] (m).
export function projectionMatrix(K, width, height, near = 0.01, far = 10) {
  const fx = K[0][0], fy = K[1][1], cx = K[0][2], cy = K[1][2];
  return [
    2 * fx / width, 0, 0, 0,
    0, 2 * fy / height, 0, 0,
    1 - 2 * (cx + 0.5) / width, 2 * (cy + 0.5) / height - 1, -(far + near) / (far - near), -1,
    0, 0, -2 * far * near / (far - near), 0,
  ];
}

// Pixel (u, v) of a head-frame point through view and projection, as the GPU computes it;
// null behind the camera. What the tests compare with OpenCV's projection.
export function projectPixel(view, projection, width, height, p) {
  const clip = multiply(projection, view);
  const v = [p[0], p[1], p[2], 1];
  const q = [0, 1, 2, 3].map((r) => v.reduce((s, x, k) => s + clip[k * 4 + r] * x, 0));
  if (q[3] <= 0) return null;
  return [((q[0] / q[3] + 1) * width) / 2 - 0.5, ((1 - q[1] / q[3]) * height) / 2 - 0.5];
}
