// The playground's 3D view: loads a GLB answer of /v1/generate with three.js, plays its
// morph-target animation, and colours the face by displacement magnitude on request.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

const SKIN = 0xd8b4a0;
// The most animation time one drawn frame advances, in seconds.
const MAX_STEP_S = 0.25;

// A perceptual colormap (viridis), sampled at 9 stops; t in [0, 1].
const VIRIDIS = [
  [0.267, 0.005, 0.329], [0.283, 0.141, 0.458], [0.254, 0.265, 0.530],
  [0.207, 0.372, 0.553], [0.164, 0.471, 0.558], [0.128, 0.567, 0.551],
  [0.135, 0.659, 0.518], [0.478, 0.821, 0.318], [0.993, 0.906, 0.144],
];

// Vertex colours are linear, the stops (and the legend) sRGB.
const VIRIDIS_LINEAR = VIRIDIS.map((rgb) => rgb.map((c) => new THREE.Color().setRGB(c, c, c).convertSRGBToLinear().r));

export function colormap(t, out, offset) {
  const x = Math.min(Math.max(t, 0), 1) * (VIRIDIS.length - 1);
  const i = Math.min(Math.floor(x), VIRIDIS.length - 2);
  const f = x - i;
  const [a, b] = [VIRIDIS_LINEAR[i], VIRIDIS_LINEAR[i + 1]];
  for (let c = 0; c < 3; c++) out[offset + c] = a[c] * (1 - f) + b[c] * f;
}

// CSS gradient of the same colormap, for the legend.
export function colormapGradient() {
  const stops = VIRIDIS.map(([r, g, b], i) =>
    `rgb(${Math.round(r * 255)} ${Math.round(g * 255)} ${Math.round(b * 255)}) ${(100 * i / (VIRIDIS.length - 1)).toFixed(1)}%`);
  return `linear-gradient(to top, ${stops.join(', ')})`;
}

export class Viewer {
  constructor(canvas, { onFrame } = {}) {
    this.canvas = canvas;
    this.onFrame = onFrame || (() => {});
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x1d2127);
    this.camera = new THREE.PerspectiveCamera(30, 1, 0.1, 1000);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.enableDamping = true;
    this.controls.listenToKeyEvents(canvas);
    this.addLights();
    this.material = new THREE.MeshStandardMaterial({ color: SKIN, roughness: 0.62, metalness: 0.0 });
    this.clock = new THREE.Clock();
    this.mesh = null;
    this.mixer = null;
    this.action = null;
    this.playing = false;
    this.fps = 30;
    this.frames = 0;
    this.colourMode = 'shaded';
    this.unitToMm = 10;
    this.maxMagnitudeMm = 0;
    this.pendingFirstFrame = null;
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
    this.renderer.setAnimationLoop(() => this.tick());
  }

  addLights() {
    this.scene.add(new THREE.HemisphereLight(0xf2f4ff, 0x3a302c, 1.1));
    const key = new THREE.DirectionalLight(0xffffff, 2.0);
    key.position.set(0.6, 0.8, 1.0);
    const fill = new THREE.DirectionalLight(0xc8d8ff, 0.6);
    fill.position.set(-1.0, 0.1, 0.6);
    const rim = new THREE.DirectionalLight(0xffffff, 0.5);
    rim.position.set(0.0, 0.5, -1.0);
    this.lights = [key, fill, rim];
    for (const light of this.lights) this.scene.add(light);
  }

  resize() {
    const { clientWidth: w, clientHeight: h } = this.canvas;
    if (w === 0 || h === 0) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  // Load a GLB (ArrayBuffer); resolves with { frames, duration } once it is in the scene.
  // `fps` is the request's; `unitToMm` converts the answer's units to millimetres.
  async load(buffer, { fps, unitToMm }) {
    const gltf = await new GLTFLoader().parseAsync(buffer, '');
    let mesh = null;
    gltf.scene.traverse((o) => { if (!mesh && o.isMesh) mesh = o; });
    if (!mesh) throw new Error('the GLB has no mesh');
    const clip = gltf.animations[0];
    if (!clip) throw new Error('the GLB has no animation');
    this.clear();
    mesh.material = this.material;
    this.mesh = mesh;
    this.scene.add(gltf.scene);
    this.fps = fps;
    this.unitToMm = unitToMm;
    this.frames = clip.tracks[0] ? clip.tracks[0].times.length : 0;
    this.mixer = new THREE.AnimationMixer(gltf.scene);
    this.action = this.mixer.clipAction(clip);
    this.action.play();
    this.duration = clip.duration;
    this.prepareColours();
    this.frame(mesh);
    this.playing = true;
    this.clock.getDelta();
    return { frames: this.frames, duration: clip.duration };
  }

  // Resolves after the first frame of the loaded animation has been drawn and shown.
  firstFrameShown() {
    return new Promise((resolve) => { this.pendingFirstFrame = resolve; });
  }

  clear() {
    if (this.mesh) {
      let root = this.mesh;
      while (root.parent && root.parent !== this.scene) root = root.parent;
      this.scene.remove(root);
      this.mesh.geometry.dispose();
    }
    this.mesh = null;
    this.mixer = null;
    this.action = null;
    this.frames = 0;
  }

  // Aim the camera at the face's front (+z), filling the view.
  frame(mesh = this.mesh) {
    if (!mesh) return;
    // the neutral's box (three's own bounding box adds every morph target's box to it)
    const box = new THREE.Box3().setFromBufferAttribute(mesh.geometry.attributes.position)
      .applyMatrix4(mesh.matrixWorld);
    const centre = box.getCenter(new THREE.Vector3());
    const size = box.getSize(new THREE.Vector3());
    const radius = 0.5 * Math.max(size.y, size.x / this.camera.aspect);
    const distance = radius / Math.tan(THREE.MathUtils.degToRad(this.camera.fov / 2)) * 1.22;
    this.camera.near = distance / 50;
    this.camera.far = distance * 50;
    this.camera.position.set(centre.x + distance * 0.18, centre.y + distance * 0.06, centre.z + distance);
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(centre);
    this.controls.update();
  }

  // The largest |displacement| over the sequence, in mm, fixes the colour scale.
  prepareColours() {
    const geometry = this.mesh.geometry;
    const targets = geometry.morphAttributes.position || [];
    const count = geometry.attributes.position.count;
    const influences = this.mesh.morphTargetInfluences || [];
    const oneHot = targets.length === this.frames;
    let max = 0;
    if (oneHot) {
      for (const t of targets) {
        const a = t.array;
        for (let v = 0; v < count; v++) {
          const m = Math.hypot(a[3 * v], a[3 * v + 1], a[3 * v + 2]);
          if (m > max) max = m;
        }
      }
    } else {
      // a rig: sample the animation at every key and take the largest combined offset
      for (let k = 0; k < this.frames; k++) {
        this.mixer.setTime(k / this.fps);
        max = Math.max(max, this.displacementMagnitudes(geometry, influences, null));
      }
      this.mixer.setTime(0);
    }
    this.maxMagnitudeMm = max * this.unitToMm;
    this.colours = new Float32Array(count * 3);
    geometry.setAttribute('color', new THREE.BufferAttribute(this.colours, 3));
    this.applyColourMode();
  }

  // Per-vertex |sum_i w_i d_i| at the current influences; writes colours when `out` is given;
  // returns the largest magnitude (model units).
  displacementMagnitudes(geometry, influences, out) {
    const targets = geometry.morphAttributes.position || [];
    const count = geometry.attributes.position.count;
    const sum = this.sum && this.sum.length === count * 3 ? this.sum : (this.sum = new Float32Array(count * 3));
    sum.fill(0);
    for (let i = 0; i < targets.length; i++) {
      const w = influences[i];
      if (!w) continue;
      const a = targets[i].array;
      for (let j = 0; j < count * 3; j++) sum[j] += w * a[j];
    }
    let max = 0;
    const scale = this.maxMagnitudeMm > 0 ? this.unitToMm / this.maxMagnitudeMm : 0;
    for (let v = 0; v < count; v++) {
      const m = Math.hypot(sum[3 * v], sum[3 * v + 1], sum[3 * v + 2]);
      if (m > max) max = m;
      if (out) colormap(m * scale, out, 3 * v);
    }
    return max;
  }

  setColourMode(mode) {
    this.colourMode = mode;
    this.applyColourMode();
  }

  applyColourMode() {
    const displacement = this.colourMode === 'displacement';
    this.material.vertexColors = displacement;
    this.material.color.set(displacement ? 0xffffff : SKIN);
    this.material.needsUpdate = true;
  }

  setWireframe(on) {
    this.material.wireframe = on;
  }

  play() { if (this.mixer) { this.playing = true; this.clock.getDelta(); } }

  pause() { this.playing = false; }

  // Show frame `k` (paused).
  seekFrame(k) {
    if (!this.mixer) return;
    this.playing = false;
    this.mixer.setTime(Math.min(k / this.fps, this.duration));
  }

  currentFrame() {
    if (!this.action) return 0;
    return Math.min(this.frames - 1, Math.round(this.action.time * this.fps));
  }

  tick() {
    // a long stall (the first draw compiles the shaders) would otherwise skip frames
    const dt = Math.min(this.clock.getDelta(), MAX_STEP_S);
    if (this.mixer && this.playing) this.mixer.update(dt);
    this.controls.update();
    if (this.mesh && this.colourMode === 'displacement') {
      this.displacementMagnitudes(this.mesh.geometry, this.mesh.morphTargetInfluences || [], this.colours);
      this.mesh.geometry.attributes.color.needsUpdate = true;
    }
    this.renderer.render(this.scene, this.camera);
    if (this.mesh) this.onFrame(this.currentFrame(), this.action.time);
    if (this.mesh && this.pendingFirstFrame) {
      const resolve = this.pendingFirstFrame;
      this.pendingFirstFrame = null;
      // the frame just drawn is on screen at the next animation frame
      requestAnimationFrame(() => resolve(performance.now()));
    }
  }
}
