// The device's video undistorted on the GPU, for the overlay: the 3D layer is drawn with
// the pinhole part of the camera model (device_camera.js), so the image under it must be
// the pinhole image too. For each output pixel (u, v) of the pinhole image the shader
// applies OpenCV's lens model forward (k1 k2 p1 p2 k3, the rational k4 k5 k6 and the thin
// prism s1..s4; the tilt terms are zero in navapp, docs/design.md "Camera model") and
// samples the captured frame there: no inverse to iterate. Used only when the device's
// calibration has a lens term; a guessed camera has none and its image is drawn as it is.
import * as THREE from "three";

const VERTEX = "void main() { gl_Position = vec4(position.xy, 0.0, 1.0); }";
const FRAGMENT = `
uniform sampler2D image;
uniform vec2 size;  // W, H (px)
uniform vec4 k;  // fx, fy, cx, cy (px, OpenCV: pixel centres at integers, v down)
uniform float d[12];  // k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4
void main() {
  float u = gl_FragCoord.x - 0.5, v = size.y - gl_FragCoord.y - 0.5;
  float x = (u - k.z) / k.x, y = (v - k.w) / k.y;
  float r2 = x * x + y * y, r4 = r2 * r2, r6 = r4 * r2;
  float radial = (1.0 + d[0] * r2 + d[1] * r4 + d[4] * r6) / (1.0 + d[5] * r2 + d[6] * r4 + d[7] * r6);
  float xd = x * radial + 2.0 * d[2] * x * y + d[3] * (r2 + 2.0 * x * x) + d[8] * r2 + d[9] * r4;
  float yd = y * radial + d[2] * (r2 + 2.0 * y * y) + 2.0 * d[3] * x * y + d[10] * r2 + d[11] * r4;
  vec2 p = (vec2(k.x * xd + k.z, k.y * yd + k.w) + 0.5) / size;
  if (p.x < 0.0 || p.x > 1.0 || p.y < 0.0 || p.y > 1.0) { gl_FragColor = vec4(0.0, 0.0, 0.0, 1.0); return; }
  gl_FragColor = vec4(texture2D(image, p).rgb, 1.0);
}`;

// A lens with any term not zero (OpenCV's dist vector, 0 to 14 numbers).
export function hasLens(dist) { return (dist || []).some((v) => v !== 0); }

export class UndistortedVideo {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({canvas, antialias: false, preserveDrawingBuffer: true});
    this.renderer.setPixelRatio(1);
    this.material = new THREE.ShaderMaterial({
      vertexShader: VERTEX, fragmentShader: FRAGMENT, depthTest: false, depthWrite: false,
      uniforms: {image: {value: null}, size: {value: new THREE.Vector2()}, k: {value: new THREE.Vector4()}, d: {value: new Array(12).fill(0)}},
    });
    const quad = new THREE.Mesh(new THREE.PlaneGeometry(2, 2), this.material);
    quad.frustumCulled = false;
    this.scene = new THREE.Scene();
    this.scene.add(quad);
    this.camera = new THREE.Camera();
    this.texture = null;
    this.size = [0, 0];
  }

  // The frame through the pinhole of ``camera`` (K, dist, width, height of its answer).
  draw(bitmap, camera) {
    const {width, height} = bitmap;
    // The last frame's bitmap is closed by now (its size reads 0): compare with our own.
    if (!this.texture || this.size[0] !== width || this.size[1] !== height) {
      if (this.texture) this.texture.dispose();
      this.size = [width, height];
      this.texture = new THREE.Texture(bitmap);
      Object.assign(this.texture, {flipY: false, colorSpace: THREE.NoColorSpace, generateMipmaps: false,
        minFilter: THREE.LinearFilter, magFilter: THREE.LinearFilter});
      this.renderer.setSize(width, height, false);  // each call reallocates the drawing buffer
    }
    this.texture.image = bitmap;
    this.texture.needsUpdate = true;
    const u = this.material.uniforms;
    u.image.value = this.texture;
    u.size.value.set(width, height);
    const K = camera.K;
    u.k.value.set(K[0][0], K[1][1], K[0][2], K[1][2]);
    for (let i = 0; i < 12; i++) u.d.value[i] = camera.dist[i] || 0;
    this.renderer.render(this.scene, this.camera);
  }
}
