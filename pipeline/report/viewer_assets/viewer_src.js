// The report's 3D viewer: plays the exported .glb (skinned mesh, skeleton animation, face morph weights).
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

// opts: {canvasParent, status, slider, play, label, glbBase64, width, height, background, autoplay}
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
  let mixer = null, fps = 30, nFrames = 1, frame = 0, playing = false, last = null;
  const render = () => renderer.render(scene, camera);
  const showFrame = (i) => {
    frame = Math.max(0, Math.min(nFrames - 1, i));
    if (mixer) mixer.setTime(frame / fps);
    opts.slider.value = String(Math.floor(frame));
    opts.label.textContent = `frame ${Math.floor(frame) + 1} / ${nFrames}`;
    render();
  };
  controls.addEventListener('change', render);
  opts.slider.addEventListener('input', () => { playing = false; opts.play.textContent = 'play'; showFrame(+opts.slider.value); });
  opts.play.addEventListener('click', () => {
    playing = !playing;
    opts.play.textContent = playing ? 'pause' : 'play';
    last = null;
  });
  const tick = (t) => {
    if (playing && mixer) {
      if (last !== null) {
        let next = frame + ((t - last) / 1000) * fps;
        if (next > nFrames - 1) next = 0;
        showFrame(next);
      }
      last = t;
    }
    requestAnimationFrame(tick);
  };
  new GLTFLoader().parse(base64ToBuffer(opts.glbBase64), '', (gltf) => {
    scene.add(gltf.scene);
    const extras = gltf.parser.json.extras || {};
    fps = extras.fps || 30;
    nFrames = (extras.frames || [0]).length;
    opts.slider.max = String(nFrames - 1);
    if (gltf.animations.length) {
      mixer = new THREE.AnimationMixer(gltf.scene);
      mixer.clipAction(gltf.animations[0]).play();
    }
    showFrame(0);
    // frame the person of frame 0: camera on +z (y-up), looking at the box centre (the report's test
    // projects the exported mesh the same way to find the person's box)
    gltf.scene.updateMatrixWorld(true);
    const box = new THREE.Box3().setFromObject(gltf.scene, true);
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
    setStatus(`${nFrames} frames at ${fps} fps; drag to orbit, scroll to zoom`, 'ready');
    requestAnimationFrame(tick);
  }, (err) => setStatus(`could not load the model: ${err}`, 'error'));
}
