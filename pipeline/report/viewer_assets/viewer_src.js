// The report's 3D viewer: plays the exported .glb of every person (skinned mesh, skeleton animation, face morph
// weights), each in its person's colour, with the stage's 3D keypoints and bones over them (toggleable).
// Source of viewer.bundle.js (three.js bundled in by esbuild: see .ci/web-deps.sh --build-viewer); the page loads
// it as a classic script so that index.html works from disk (file://) with no network and no server.
import * as THREE from 'three';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';

export const THREE_REVISION = THREE.REVISION;

function base64ToBuffer(b64) {
  const bin = atob(b64);
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out.buffer;
}

function srgb(rgb, scale = 1) {
  return new THREE.Color().setRGB((rgb[0] / 255) * scale, (rgb[1] / 255) * scale, (rgb[2] / 255) * scale,
    THREE.SRGBColorSpace);
}

// One person's keypoints over the frames: points and bones, updated per frame (missing keypoints are NaN).
class KeypointTrack {
  constructor(person, frames, bones, group) {
    this.values = new Float32Array(base64ToBuffer(person.data));
    this.nKeypoints = this.values.length / (3 * frames.length);
    this.index = new Map(frames.map((f, i) => [f, i]));
    this.bones = bones;
    const colour = srgb(person.color || [40, 40, 40], 0.55);
    this.points = new THREE.Points(new THREE.BufferGeometry(),
      new THREE.PointsMaterial({ color: colour, size: 5, sizeAttenuation: false, depthTest: false }));
    this.points.geometry.setAttribute('position', new THREE.BufferAttribute(new Float32Array(this.nKeypoints * 3), 3));
    this.lines = new THREE.LineSegments(new THREE.BufferGeometry(),
      new THREE.LineBasicMaterial({ color: colour, depthTest: false }));
    this.lines.geometry.setAttribute('position', new THREE.BufferAttribute(new Float32Array(bones.length * 6), 3));
    this.points.renderOrder = this.lines.renderOrder = 10;
    group.add(this.lines, this.points);
  }

  at(i, k) {
    const o = (i * this.nKeypoints + k) * 3, v = this.values;
    return Number.isFinite(v[o]) && Number.isFinite(v[o + 1]) && Number.isFinite(v[o + 2]) ? [v[o], v[o + 1], v[o + 2]] : null;
  }

  box(frame, box) {
    const i = this.index.get(frame);
    if (i === undefined) return;
    for (let k = 0; k < this.nKeypoints; k++) {
      const p = this.at(i, k);
      if (p) box.expandByPoint(new THREE.Vector3(p[0], p[1], p[2]));
    }
  }

  show(frame) {
    const i = this.index.get(frame);
    const pts = this.points.geometry.attributes.position, seg = this.lines.geometry.attributes.position;
    let n = 0, m = 0;
    if (i !== undefined) {
      for (let k = 0; k < this.nKeypoints; k++) {
        const p = this.at(i, k);
        if (p) pts.array.set(p, 3 * n++);
      }
      for (const [a, b] of this.bones) {
        const p = this.at(i, a), q = this.at(i, b);
        if (p && q) { seg.array.set(p, 3 * m++); seg.array.set(q, 3 * m++); }
      }
    }
    pts.needsUpdate = seg.needsUpdate = true;
    this.points.geometry.setDrawRange(0, n);
    this.lines.geometry.setDrawRange(0, m);
    this.points.geometry.computeBoundingSphere();
    this.lines.geometry.computeBoundingSphere();
  }
}

// opts: {canvasParent, status, slider, play, label, keypointsToggle, width, height, fov, margin, background,
//        autoplay, models: [{glbBase64, color: [r, g, b] | null, label}], glbBase64 (one model, no colour),
//        keypoints: {frames: [frame numbers], bones: [[a, b], ...], persons: [{label, color, data: base64 of
//        float32 (frame, keypoint, xyz) in the glTF's y-up frame, NaN where missing}]} | null}
export function start(opts) {
  const status = opts.status;
  const setStatus = (text, state) => {
    status.textContent = text;
    document.body.dataset.viewer = state;
  };
  setStatus('loading the model...', 'loading');
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  renderer.setSize(opts.width, opts.height);
  renderer.setClearColor(new THREE.Color(opts.background), 1);
  opts.canvasParent.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.add(new THREE.HemisphereLight(0xffffff, 0x555555, 2.0));
  const sun = new THREE.DirectionalLight(0xffffff, 1.5);
  sun.position.set(1, 2, 3);
  scene.add(sun);
  const camera = new THREE.PerspectiveCamera(opts.fov, opts.width / opts.height, 0.01, 100);
  const controls = new OrbitControls(camera, renderer.domElement);
  const keypointGroup = new THREE.Group();
  scene.add(keypointGroup);
  const models = opts.models || (opts.glbBase64 ? [{ glbBase64: opts.glbBase64, color: null }] : []);
  let people = [], tracks = [], frames = [0], fps = 30, frame = 0, playing = false, last = null;
  const render = () => renderer.render(scene, camera);
  const showFrame = (i) => {
    frame = Math.max(0, Math.min(frames.length - 1, i));
    const number = frames[Math.floor(frame)];
    for (const p of people) {
      const j = p.index.get(number);
      p.scene.visible = j !== undefined;
      if (p.mixer && j !== undefined) p.mixer.setTime((j + (frame - Math.floor(frame))) / p.fps);
    }
    for (const t of tracks) t.show(number);
    opts.slider.value = String(Math.floor(frame));
    opts.label.textContent = `frame ${number} (${Math.floor(frame) + 1} / ${frames.length})`;
    render();
  };
  controls.addEventListener('change', render);
  opts.slider.addEventListener('input', () => { playing = false; opts.play.textContent = 'play'; showFrame(+opts.slider.value); });
  opts.play.addEventListener('click', () => {
    playing = !playing;
    opts.play.textContent = playing ? 'pause' : 'play';
    last = null;
  });
  if (opts.keypointsToggle) {
    const apply = () => { keypointGroup.visible = opts.keypointsToggle.checked; render(); };
    opts.keypointsToggle.addEventListener('change', apply);
    keypointGroup.visible = opts.keypointsToggle.checked;
  }
  const tick = (t) => {
    if (playing && frames.length > 1) {
      if (last !== null) {
        let next = frame + ((t - last) / 1000) * fps;
        if (next > frames.length - 1) next = 0;
        showFrame(next);
      }
      last = t;
    }
    requestAnimationFrame(tick);
  };
  const loader = new GLTFLoader();
  const parse = (m) => new Promise((resolve, reject) => loader.parse(base64ToBuffer(m.glbBase64), '', resolve, reject));
  Promise.all(models.map(parse)).then((gltfs) => {
    people = gltfs.map((gltf, k) => {
      scene.add(gltf.scene);
      const extras = gltf.parser.json.extras || {};
      const own = extras.frames || [0];
      const colour = models[k].color;
      if (colour) {
        gltf.scene.traverse((o) => {
          if (o.isMesh) {
            o.material = o.material.clone();
            o.material.color = srgb(colour);
          }
        });
      }
      const p = { scene: gltf.scene, fps: extras.fps || 30, frames: own, index: new Map(own.map((f, i) => [f, i])), mixer: null };
      if (gltf.animations.length) {
        p.mixer = new THREE.AnimationMixer(gltf.scene);
        p.mixer.clipAction(gltf.animations[0]).play();
      }
      return p;
    });
    const kp = opts.keypoints;
    if (kp && kp.persons.length) tracks = kp.persons.map((person) => new KeypointTrack(person, kp.frames, kp.bones, keypointGroup));
    if (people.length) {
      frames = people[0].frames;
      fps = people[0].fps;
    } else if (kp) {
      frames = kp.frames;
      fps = kp.fps || 30;
    }
    opts.slider.max = String(frames.length - 1);
    showFrame(0);
    // frame the people of the first frame: camera on +z (y-up), looking at the box centre (the report's test
    // projects the exported mesh the same way to find the person's box)
    const box = new THREE.Box3();
    for (const p of people) {
      p.scene.updateMatrixWorld(true);
      if (p.scene.visible) box.union(new THREE.Box3().setFromObject(p.scene, true));
    }
    if (box.isEmpty()) for (const t of tracks) t.box(frames[0], box);
    if (box.isEmpty()) box.set(new THREE.Vector3(-1, -1, -1), new THREE.Vector3(1, 1, 1));
    const centre = box.getCenter(new THREE.Vector3()), size = box.getSize(new THREE.Vector3());
    const half = Math.tan((opts.fov * Math.PI) / 360);
    const dist = opts.margin * 0.5 * Math.max(size.y, size.x / camera.aspect) / half + size.z / 2;
    camera.position.set(centre.x, centre.y, centre.z + dist);
    controls.target.copy(centre);
    camera.lookAt(centre);
    controls.update();
    showFrame(0);
    playing = !!opts.autoplay;
    opts.play.textContent = playing ? 'pause' : 'play';
    const what = people.length ? `${people.length} ${people.length > 1 ? 'people' : 'person'}` : 'keypoints';
    setStatus(`${what}, ${frames.length} frames at ${fps} fps; drag to orbit, scroll to zoom`, 'ready');
    requestAnimationFrame(tick);
  }).catch((err) => setStatus(`could not load the model: ${err}`, 'error'));
}
