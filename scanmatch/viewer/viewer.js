// The scanmatch viewer: template and scan side by side, orbit, pick a point to see its match, step frames.
// Embedded by scanmatch/view.py into a self-contained page, after three.min.js (the global THREE) and the
// data block <script id="scanmatch-data" type="application/json"> whose layout view.py documents.
"use strict";
(async function () {
  const data = JSON.parse(document.getElementById("scanmatch-data").textContent);
  const api = { ready: false, frame: 0, renders: 0, pick: null, markers: {} };
  window.scanmatchViewer = api;
  const info = document.getElementById("info");

  // ---------------------------------------------------------------- decoding
  async function unpack(text, Type) {
    // base64 of zlib-deflated little-endian bytes; fetch() decodes a data: URL without a copy per character.
    const packed = await (await fetch("data:application/octet-stream;base64," + text)).blob();
    const raw = await new Response(packed.stream().pipeThrough(new DecompressionStream("deflate"))).arrayBuffer();
    return new Type(raw);
  }
  function dequantise(q, quant) {
    const out = new Float32Array(q.length);
    for (let i = 0; i < q.length; i++) out[i] = quant.lo[i % 3] + q[i] * quant.step[i % 3];
    return out;
  }
  const T = data.template;
  const templateFaces = await unpack(T.faces, T.faces_type === "u16" ? Uint16Array : Uint32Array);
  // The colours are sRGB (as in the coloured PLYs and the PNG); three.js lights in linear RGB.
  const toLinear = (c) => (c <= 0.04045 ? c / 12.92 : Math.pow((c + 0.055) / 1.055, 2.4));
  const templateColors = new Float32Array(await unpack(T.colors, Uint8Array)).map((c) => toLinear(c / 255));
  const nT = T.n_vertices;
  // Template positions per frame: uint16 deltas from the previous frame (the first from zero); the
  // running sum wraps modulo 2^16 exactly as the encoder's subtraction did.
  const templatePositions = [];
  let running = new Uint16Array(nT * 3);
  for (const blob of T.positions) {
    const delta = await unpack(blob, Uint16Array);
    const next = new Uint16Array(nT * 3);
    for (let i = 0; i < next.length; i++) next[i] = running[i] + delta[i];
    running = next;
    templatePositions.push(dequantise(next, T.quant));
  }
  const frames = [];
  for (const [index, f] of data.frames.entries()) {
    const frame = { name: f.name, visible: await unpack(f.visible, Uint8Array), scan: null };
    if (f.match) {  // a single scan: the template's points on the scan, apart from the template itself
      frame.match = dequantise(await unpack(f.match.positions, Uint16Array), f.match.quant);
      frame.matchFound = await unpack(f.match.found, Uint8Array);
    } else {  // a sequence: the tracked template is its own position on the scan
      frame.match = templatePositions[Math.min(index, templatePositions.length - 1)];
      frame.matchFound = frame.visible;
    }
    if (f.scan) {
      const s = f.scan;
      frame.scan = {
        positions: dequantise(await unpack(s.positions, Uint16Array), s.quant),
        faces: await unpack(s.faces, s.faces_type === "u16" ? Uint16Array : Uint32Array),
        map: await unpack(s.map, Int32Array),
      };
    }
    frames.push(frame);
  }

  // ---------------------------------------------------------------- scenes
  const canvas = document.getElementById("view");
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setClearColor(0xffffff, 1);
  const camera = new THREE.PerspectiveCamera(35, 1, data.radius / 100, data.radius * 100);
  const up = new THREE.Vector3(...data.camera.up);
  const toward = new THREE.Vector3(...data.camera.toward);
  camera.up.copy(up);
  const distance = (1.1 * data.radius) / Math.tan((35 * Math.PI) / 360);
  camera.position.copy(toward.clone().multiplyScalar(distance));
  const controls = new THREE.OrbitControls(camera, canvas);
  controls.target.set(0, 0, 0);
  controls.update();
  const grey = [0.72, 0.72, 0.72].map(toLinear);

  function side(center) {
    const scene = new THREE.Scene();
    // The contact sheets' light: 0.35 ambient plus 0.65 from a head light, so a surface facing the viewer shows
    // its colour. three.js' Lambert divides by pi, hence the factors.
    scene.add(new THREE.AmbientLight(0xffffff, 0.35 * Math.PI));
    const light = new THREE.DirectionalLight(0xffffff, 0.65 * Math.PI);
    scene.add(light);
    const group = new THREE.Group();
    group.position.set(-center[0], -center[1], -center[2]);
    scene.add(group);
    const material = new THREE.MeshLambertMaterial({ vertexColors: true, side: THREE.DoubleSide });
    const mesh = new THREE.Mesh(new THREE.BufferGeometry(), material);
    group.add(mesh);
    const markerSize = data.radius * 0.025;
    const marker = (color) => {
      const m = new THREE.Mesh(new THREE.SphereGeometry(markerSize, 16, 12),
        new THREE.MeshBasicMaterial({ color, depthTest: false }));
      m.renderOrder = 10;
      m.visible = false;
      group.add(m);
      return m;
    };
    // picked: where the user clicked on this side; match: the corresponding point of a pick on the other side.
    return { scene, light, group, mesh, picked: marker(0x202020), match: marker(0xff1010) };
  }
  const left = side(data.centers.template);
  const right = side(data.centers.scan);
  api.markers = { template: left, scan: right };

  function setGeometry(target, positions, faces, colors) {
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(positions, 3));
    g.setAttribute("color", new THREE.BufferAttribute(colors, 3));
    g.setIndex(new THREE.BufferAttribute(faces, 1));
    g.computeVertexNormals();
    g.computeBoundingSphere();
    target.mesh.geometry.dispose();
    target.mesh.geometry = g;
  }
  function templateColorsOf(frame) {
    const c = new Float32Array(nT * 3);
    for (let v = 0; v < nT; v++)
      for (let k = 0; k < 3; k++) c[3 * v + k] = frame.visible[v] ? templateColors[3 * v + k] : grey[k];
    return c;
  }
  function scanColorsOf(scan) {
    const n = scan.map.length, c = new Float32Array(n * 3);
    for (let s = 0; s < n; s++)
      for (let k = 0; k < 3; k++) c[3 * s + k] = scan.map[s] >= 0 ? templateColors[3 * scan.map[s] + k] : grey[k];
    return c;
  }
  const scanColors = frames.map((f) => (f.scan ? scanColorsOf(f.scan) : null));
  function templatePositionsOf(index) {
    return templatePositions[Math.min(index, templatePositions.length - 1)];
  }

  // ---------------------------------------------------------------- picking
  function vertexAt(array, v) {
    return new THREE.Vector3(array[3 * v], array[3 * v + 1], array[3 * v + 2]);
  }
  function showPick() {
    const frame = frames[api.frame];
    for (const m of [left.picked, left.match, right.picked, right.match]) m.visible = false;
    const pick = api.pick;
    if (!pick) return;
    const tpos = templatePositionsOf(api.frame);
    let text;
    if (pick.side === "scan" && pick.frame === api.frame && frame.scan) {
      right.picked.position.copy(vertexAt(frame.scan.positions, pick.scanVertex));
      right.picked.visible = true;
      const m = frame.scan.map[pick.scanVertex];
      if (m >= 0) {
        left.match.position.copy(vertexAt(tpos, m));
        left.match.visible = true;
        text = `scan vertex ${pick.scanVertex} matches template vertex ${m}`;
      } else text = `scan vertex ${pick.scanVertex} has no match`;
    } else if (pick.templateVertex < 0) {
      text = `scan vertex ${pick.scanVertex} of frame ${frames[pick.frame].name} has no match`;
    } else {
      const v = pick.templateVertex;
      left.picked.position.copy(vertexAt(tpos, v));
      left.picked.visible = true;
      if (frame.matchFound[v]) {
        right.match.position.copy(vertexAt(frame.match, v));
        right.match.visible = true;
        text = `template vertex ${v}` + (pick.side === "scan" ? ` (picked on frame ${frames[pick.frame].name})` : "") +
          ` is on the scan`;
      } else text = `template vertex ${v} is not seen on this scan`;
    }
    info.textContent = text;
  }
  function nearestCorner(hit, positions) {
    const local = hit.object.worldToLocal(hit.point.clone());
    let best = -1, bestD = Infinity;
    for (const k of [hit.face.a, hit.face.b, hit.face.c]) {
      const d = vertexAt(positions, k).distanceTo(local);
      if (d < bestD) { bestD = d; best = k; }
    }
    return best;
  }
  const raycaster = new THREE.Raycaster();
  function pickAt(clientX, clientY) {
    const rect = canvas.getBoundingClientRect();
    const half = rect.width / 2;
    const onScan = clientX - rect.left >= half;
    const x0 = rect.left + (onScan ? half : 0);
    const ndc = new THREE.Vector2(((clientX - x0) / half) * 2 - 1, -((clientY - rect.top) / rect.height) * 2 + 1);
    const target = onScan ? right : left;
    if (onScan && !frames[api.frame].scan) return null;  // the hidden mesh of another frame is not this one's
    target.scene.updateMatrixWorld();
    raycaster.setFromCamera(ndc, camera);
    const hits = raycaster.intersectObject(target.mesh, false);
    if (!hits.length) return null;
    const frame = frames[api.frame];
    if (onScan) {
      const s = nearestCorner(hits[0], frame.scan.positions);
      const m = frame.scan.map[s];
      api.pick = { side: "scan", frame: api.frame, scanVertex: s, templateVertex: m };
    } else {
      api.pick = { side: "template", templateVertex: nearestCorner(hits[0], templatePositionsOf(api.frame)) };
    }
    showPick();
    draw();
    return api.pick;
  }
  let down = null;
  canvas.addEventListener("pointerdown", (e) => { down = [e.clientX, e.clientY]; });
  canvas.addEventListener("pointerup", (e) => {
    // A click picks; a drag orbits (OrbitControls) and picks nothing.
    if (down && Math.hypot(e.clientX - down[0], e.clientY - down[1]) < 4) pickAt(e.clientX, e.clientY);
    down = null;
  });

  // ---------------------------------------------------------------- frames and drawing
  const slider = document.getElementById("frame");
  const label = document.getElementById("frame-label");
  function setFrame(index) {
    index = Math.max(0, Math.min(frames.length - 1, index));
    api.frame = index;
    const frame = frames[index];
    setGeometry(left, templatePositionsOf(index), templateFaces, templateColorsOf(frame));
    right.mesh.visible = !!frame.scan;
    if (frame.scan) setGeometry(right, frame.scan.positions, frame.scan.faces, scanColors[index]);
    slider.value = String(index);
    label.textContent = `${frame.name} (${index + 1}/${frames.length})` + (frame.scan ? "" : ", no scan mesh");
    showPick();
    draw();
  }
  function draw() {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== Math.floor(w * renderer.getPixelRatio()) ||
        canvas.height !== Math.floor(h * renderer.getPixelRatio())) renderer.setSize(w, h, false);
    camera.aspect = w / 2 / h;
    camera.updateProjectionMatrix();
    renderer.setScissorTest(true);
    for (const [s, x] of [[left, 0], [right, w / 2]]) {
      s.light.position.copy(camera.position);
      renderer.setViewport(x, 0, w / 2, h);
      renderer.setScissor(x, 0, w / 2, h);
      renderer.render(s.scene, camera);
    }
    api.renders += 1;
  }
  controls.addEventListener("change", draw);
  window.addEventListener("resize", draw);
  slider.max = String(frames.length - 1);
  slider.addEventListener("input", () => setFrame(Number(slider.value)));
  document.getElementById("prev").addEventListener("click", () => setFrame(api.frame - 1));
  document.getElementById("next").addEventListener("click", () => setFrame(api.frame + 1));
  let timer = null;
  const play = document.getElementById("play");
  play.addEventListener("click", () => {
    if (timer) { clearInterval(timer); timer = null; play.textContent = "play"; return; }
    play.textContent = "pause";
    timer = setInterval(() => setFrame((api.frame + 1) % frames.length), 1000 / data.fps);
  });
  window.addEventListener("keydown", (e) => {
    if (e.key === "ArrowRight") setFrame(api.frame + 1);
    if (e.key === "ArrowLeft") setFrame(api.frame - 1);
  });
  if (frames.length < 2) document.getElementById("frames").style.display = "none";

  // For tests and scripts: where a point of one side is drawn on the page, in client pixels.
  api.project = function (sideName, xyz) {
    const s = sideName === "scan" ? right : left;
    const rect = canvas.getBoundingClientRect();
    const p = new THREE.Vector3(...xyz).add(s.group.position).project(camera);
    const x0 = rect.left + (sideName === "scan" ? rect.width / 2 : 0);
    return [x0 + ((p.x + 1) / 2) * (rect.width / 2), rect.top + ((1 - p.y) / 2) * rect.height];
  };
  api.setFrame = setFrame;
  api.pickAt = pickAt;
  api.markerState = () => Object.fromEntries(
    [["template", left], ["scan", right]].map(([n, s]) => [n, {
      picked: s.picked.visible ? s.picked.position.toArray() : null,
      match: s.match.visible ? s.match.position.toArray() : null,
    }]));
  setFrame(0);
  info.textContent = "click a point on either mesh to see its match; drag to orbit, wheel to zoom";
  api.ready = true;
})().catch((err) => {
  document.getElementById("info").textContent = "the viewer failed: " + err;
  window.scanmatchViewer = { ready: false, error: String(err) };
});
