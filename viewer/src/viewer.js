// The offline viewer of the pipeline's HTML pages. nphm_core/scans/viewer.py writes a page
// with this bundle inlined and the scene as JSON in <script id="nphm-scene">: panels side
// by side, each a list of layers (meshes or points), all seen by one camera, so orbiting
// one panel orbits every panel. Nothing is fetched: the page works from file://.
//
// URL hash: #hide=<layer>,<layer> hides layers by name when the page opens (the browser
// tests use it). When the first frame is drawn, <body data-ready="ms"> holds the time
// since navigation started and the title ends with " [ready]".

import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

// Every array is gzip-compressed, then base64; the browser's own DecompressionStream
// inflates it (no library, no network).
function fromBase64(text) {
  if (Uint8Array.fromBase64) return Uint8Array.fromBase64(text);
  const binary = atob(text);
  const bytes = new Uint8Array(binary.length);
  for (let i = 0; i < binary.length; i++) bytes[i] = binary.charCodeAt(i);
  return bytes;
}

async function decode(base64, Type) {
  const bytes = fromBase64(base64);
  const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("gzip"));
  return new Type(await new Response(stream).arrayBuffer());
}

// Positions arrive as uint16 per axis over the scene's box (the page stays small).
async function positions(layer, box) {
  const q = await decode(layer.positions, Uint16Array);
  const out = new Float32Array(q.length);
  for (let i = 0; i < q.length; i++) {
    const axis = i % 3;
    out[i] = box.min[axis] + (q[i] / 65535) * (box.max[axis] - box.min[axis]);
  }
  return out;
}

async function layerObject(layer, box) {
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.BufferAttribute(await positions(layer, box), 3));
  if (layer.colors) {
    geometry.setAttribute("color", new THREE.BufferAttribute(await decode(layer.colors, Uint8Array), 3, true));
  }
  if (layer.kind === "points") {
    const material = new THREE.PointsMaterial({
      size: layer.point_size,
      sizeAttenuation: false,
      vertexColors: Boolean(layer.colors),
      color: layer.colors ? 0xffffff : new THREE.Color(layer.color),
    });
    return new THREE.Points(geometry, material);
  }
  geometry.setIndex(new THREE.BufferAttribute(await decode(layer.faces, Uint32Array), 1));
  geometry.computeVertexNormals();
  const material = new THREE.MeshStandardMaterial({
    vertexColors: Boolean(layer.colors),
    color: layer.colors ? 0xffffff : new THREE.Color(layer.color),
    roughness: 0.8,
    metalness: 0.0,
    side: THREE.DoubleSide,
  });
  return new THREE.Mesh(geometry, material);
}

function colourBar(bar) {
  const element = document.createElement("div");
  element.className = "colour-bar";
  const stops = bar.colors.map((c, i) => `rgb(${c.join(",")}) ${(100 * i) / (bar.colors.length - 1)}%`);
  element.innerHTML =
    `<div class="label">${bar.label}</div>` +
    `<div class="ramp" style="background: linear-gradient(to right, ${stops.join(", ")})"></div>` +
    `<div class="ends"><span>${bar.min}</span><span>${bar.max} ${bar.unit}</span></div>`;
  return element;
}

async function start() {
  const scene = JSON.parse(document.getElementById("nphm-scene").textContent);
  const hidden = new Set(
    (new URLSearchParams(location.hash.slice(1)).get("hide") || "").split(",").filter(Boolean),
  );
  const box = scene.box;
  const centre = new THREE.Vector3(...box.min.map((v, i) => (v + box.max[i]) / 2));
  const size = Math.max(...box.max.map((v, i) => v - box.min[i]));

  const view = document.getElementById("view");
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio);
  renderer.setClearColor(0xffffff);
  renderer.setScissorTest(true);
  view.appendChild(renderer.domElement);

  const camera = new THREE.PerspectiveCamera(25, 1, size / 100, size * 100);
  const home = () => {
    camera.position.copy(centre).add(new THREE.Vector3(0, 0, size * 2.6));
    camera.up.set(0, 1, 0);
    controls.target.copy(centre);
    controls.update();
  };
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.enableDamping = false;

  camera.add(new THREE.DirectionalLight(0xffffff, 1.4));
  const panels = [];
  for (const panel of scene.panels) {
    const group = new THREE.Scene();
    group.add(new THREE.HemisphereLight(0xffffff, 0x8a8a8a, 1.6));
    const objects = {};
    for (const layer of panel.layers) {
      const object = await layerObject(layer, box);
      object.visible = layer.visible && !hidden.has(layer.name);
      objects[layer.name] = object;
      group.add(object);
    }
    panels.push({ panel, group, objects });
  }

  const labels = document.getElementById("labels");
  const toggles = document.getElementById("layers");
  for (const { panel } of panels) {
    const title = document.createElement("div");
    title.className = "panel-title";
    title.textContent = panel.title;
    labels.appendChild(title);
  }
  const names = [...new Set(scene.panels.flatMap((p) => p.layers.map((l) => l.name)))];
  for (const name of names) {
    const label = document.createElement("label");
    const box = document.createElement("input");
    box.type = "checkbox";
    box.dataset.layer = name;
    box.checked = panels.some((p) => p.objects[name] && p.objects[name].visible);
    box.addEventListener("change", () => {
      for (const p of panels) if (p.objects[name]) p.objects[name].visible = box.checked;
      draw();
    });
    label.append(box, " " + name);
    toggles.appendChild(label);
  }
  if (scene.colour_bar) document.getElementById("legend").appendChild(colourBar(scene.colour_bar));

  function draw() {
    const width = view.clientWidth;
    const height = view.clientHeight;
    const each = width / panels.length;
    camera.aspect = each / height;
    camera.updateProjectionMatrix();
    panels.forEach(({ group }, index) => {
      // One camera in every panel: it (and the light it carries) joins the panel drawn.
      group.add(camera);
      renderer.setViewport(index * each, 0, each, height);
      renderer.setScissor(index * each, 0, each, height);
      renderer.render(group, camera);
    });
  }
  function resize() {
    renderer.setSize(view.clientWidth, view.clientHeight, false);
    draw();
  }
  controls.addEventListener("change", draw);
  window.addEventListener("resize", resize);
  document.getElementById("reset").addEventListener("click", () => {
    home();
    draw();
  });
  document.getElementById("screenshot").addEventListener("click", () => {
    const link = document.createElement("a");
    link.download = (scene.title || "view").replace(/[^\w.-]+/g, "_") + ".png";
    link.href = renderer.domElement.toDataURL("image/png");
    link.click();
  });
  home();
  resize();
  document.body.dataset.ready = String(Math.round(performance.now()));
  document.title += " [ready]";
}

window.addEventListener("DOMContentLoaded", start);
