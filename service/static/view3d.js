// The 3D view: the tile GLBs in three.js (installed from npm by install.sh and served by the gateway, no CDN),
// each tile replaced when its update arrives (only its changed images, where the update is texture-only). glTF is
// y-up; the floor's x, y are the world's x, -z.
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

const box = document.getElementById("view3d");
if (!window.dashboard.ready) await new Promise(r => window.addEventListener("dashboard-ready", r, { once: true }));
let renderer;
try {
  renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
} catch (err) {
  box.textContent = `3D view unavailable here (no WebGL): ${err.message}`;
}
if (renderer) {
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x0d0e11);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x404040, 2.5));
  const camera = new THREE.PerspectiveCamera(50, 1, 0.5, 2000);
  const controls = new OrbitControls(camera, renderer.domElement);
  box.appendChild(renderer.domElement);
  const loader = new GLTFLoader();
  const groups = {};
  let framed = false;

  function resize() {
    const w = box.clientWidth, h = Math.round(w * 0.6);
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
  }

  function frameAll() {  // the whole grid from above and to the south, looking at its centre
    const g = window.dashboard.grid;
    const b = new THREE.Box3();
    if (g) b.set(new THREE.Vector3(0, 0, -g.nj * g.size_m), new THREE.Vector3(g.ni * g.size_m, 3, 0));
    else Object.values(groups).forEach(x => b.expandByObject(x));
    if (b.isEmpty()) return;
    const c = b.getCenter(new THREE.Vector3()), r = b.getSize(new THREE.Vector3()).length();
    camera.position.set(c.x, c.y + 0.75 * r, c.z + 0.55 * r);
    controls.target.copy(c);
    controls.update();
    framed = true;
  }

  const wanted = {};  // the newest version asked of each tile: a slower, older answer is dropped
  function load(key, version) {
    wanted[key] = version;
    loader.load(`/api/tiles/${key}.glb?v=${version}`, gltf => {
      if (wanted[key] !== version) return;
      if (groups[key]) scene.remove(groups[key]);
      groups[key] = gltf.scene;
      scene.add(gltf.scene);
      window.dashboard.loaded3d[key] = version;
      if (!framed) frameAll();
    });
  }

  // a whole-floor GLB (the periodic assemble job's) in place of the live tiles; resolves to its triangle count
  window.dashboard.showFloor = url => new Promise((resolve, reject) => loader.load(url, gltf => {
    Object.keys(groups).forEach(k => { scene.remove(groups[k]); delete groups[k]; });
    groups.floor = gltf.scene;
    scene.add(gltf.scene);
    frameAll();
    let triangles = 0;
    gltf.scene.traverse(o => {
      if (o.isMesh) triangles += (o.geometry.index ? o.geometry.index.count : o.geometry.attributes.position.count) / 3;
    });
    resolve(triangles);
  }, undefined, reject));

  // a texture-only update: the tile's mesh stays, the images of the parts that changed are swapped in; a view that
  // does not hold the version the update patches loads the whole tile instead
  const textures = new THREE.TextureLoader();
  function retexture(key, version, parts, base) {
    const group = groups[key], meshes = {};
    if (group) group.traverse(o => { if (o.isMesh) meshes[o.userData.name || o.name] = o; });
    if (!group || window.dashboard.loaded3d[key] !== base || parts.some(p => !(meshes[p] && meshes[p].material.map)))
      return load(key, version);
    window.dashboard.loaded3d[key] = version;  // the next update in the chain patches this one
    wanted[key] = version;
    Promise.all(parts.map(p => textures.loadAsync(`/api/tiles/${key}/textures/${p}?v=${version}`))).then(maps => {
      if (wanted[key] !== version) return maps.forEach(m => m.dispose());  // a newer update overtook this one
      parts.forEach((p, i) => {
        const material = meshes[p].material, old = material.map, map = maps[i];
        map.flipY = false;  // glTF's texture convention, as GLTFLoader sets it
        map.colorSpace = old.colorSpace;
        map.wrapS = old.wrapS; map.wrapT = old.wrapT;
        map.magFilter = old.magFilter; map.minFilter = old.minFilter;
        material.map = map;
        material.needsUpdate = true;
        old.dispose();
      });
      window.dashboard.retextured = (window.dashboard.retextured || 0) + 1;
    }, () => load(key, version));
  }

  window.dashboard.loaded3d = {};
  window.dashboard.on3d = (key, version, removed, parts, base) => {
    if (removed) { if (groups[key]) scene.remove(groups[key]); delete groups[key]; }
    else if (parts) retexture(key, version, parts, base);
    else load(key, version);
  };
  for (const [key, t] of Object.entries(window.dashboard.tiles)) if (t.version) load(key, t.version);
  resize();
  window.addEventListener("resize", resize);
  renderer.setAnimationLoop(() => { controls.update(); renderer.render(scene, camera); });
}
