// brachyprep view: the page.  Asks the local server (cli/view.py) for the scene once, then for the
// state at a depth (/api/move) and for TRUS frames (/api/trus.png), each one request at a time: the
// page never queues more work than the server can do, so it follows the slider at the server's pace.
// Units: mm and N, scene frame (z along the needle, from the template towards the base).
import * as THREE from 'three';
import { OrbitControls } from '/static/vendor/OrbitControls.min.js';

const $ = (id) => document.getElementById(id);
const COLOURS = { box: 0xb8b8b8, prostate: 0xd9775b, urethra: 0xe9c46a, rectum: 0x6a994e, bladder: 0x4f86c6 };
const PALETTE = [0x9b5de5, 0xf15bb5, 0x00bbf9, 0x00f5d4, 0xfee440];
const OPACITY = { box: 0.06 };
// shown unticked: the box's surface is the outer box, a translucent cube over everything (and the most
// expensive thing to draw on a software WebGL)
const HIDDEN = new Set(['box']);
const NEEDLE_MATERIAL = new THREE.MeshLambertMaterial({ color: 0x333333 });
// turbo-like stops for |u| (the legend's gradient)
const STOPS = [[0.19, 0.07, 0.23], [0.27, 0.53, 0.98], [0.10, 0.89, 0.71], [0.64, 0.99, 0.24],
  [0.98, 0.73, 0.22], [0.89, 0.27, 0.04], [0.48, 0.02, 0.01]];

const viewer = { ready: false, state: null, stats: { moves: 0, trus: 0, moveMs: [], trusMs: [], applyMs: [] }, errors: [] };
window.viewer = viewer;

let scene3, camera, renderer, controls, posAttr, colAttr, nominal, needleMesh = null, planeLoop;
let sc = null, hole = null, maxDepth = 60, wanted = null, moving = false, playing = false;
let trusBusy = false, trusWanted = false, trusUrl = null;
const meshes = [];
const clip = new THREE.Plane(new THREE.Vector3(1, 0, 0), 0);
const moveTimes = [], trusTimes = [];

function fail(err) {
  const msg = String(err && err.message ? err.message : err);
  viewer.errors.push(msg);
  $('error').textContent = msg;
}

async function api(path) {
  const r = await fetch(path);
  if (!r.ok) {
    let msg = r.statusText;
    try { msg = (await r.json()).error; } catch (e) { /* not JSON */ }
    throw new Error(msg);
  }
  return r;
}

function colourOf(t) {
  const x = Math.min(Math.max(t, 0), 1) * (STOPS.length - 1);
  const i = Math.min(Math.floor(x), STOPS.length - 2), f = x - i;
  return STOPS[i].map((a, k) => a + f * (STOPS[i + 1][k] - a));
}

// One draw per display frame, however many updates arrive in it; on a software WebGL at most one
// every MIN_DRAW_MS_SOFT, so that drawing on the CPU leaves the simulator its share of it.
const MIN_DRAW_MS_SOFT = 50;
let drawQueued = false, lastDraw = -1e9;
function render() {
  if (drawQueued) return;
  drawQueued = true;
  const wait = viewer.softwareGL ? Math.max(0, lastDraw + MIN_DRAW_MS_SOFT - performance.now()) : 0;
  const draw = () => {
    drawQueued = false;
    lastDraw = performance.now();
    renderer.render(scene3, camera);
    viewer.draws = (viewer.draws || 0) + 1;
  };
  if (wait > 0) setTimeout(() => requestAnimationFrame(draw), wait);
  else requestAnimationFrame(draw);
}

// A software WebGL (SwiftShader, llvmpipe: no GPU, as in a headless test) draws on the CPU the server
// needs: there the page draws without antialiasing at one pixel per CSS pixel.
function softwareGL() {
  try {
    const gl = document.createElement('canvas').getContext('webgl2') || document.createElement('canvas').getContext('webgl');
    const ext = gl.getExtension('WEBGL_debug_renderer_info');
    const name = String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
    const m = name.match(/swiftshader|llvmpipe|softpipe|software/i);
    return m ? m[0] : null;
  } catch (e) { return null; }
}

function rate(times) {
  const now = performance.now();
  while (times.length && now - times[0] > 1000) times.shift();
  return times.length;
}

function buildScene() {
  const view = $('view');
  const soft = softwareGL();
  viewer.softwareGL = soft;
  renderer = new THREE.WebGLRenderer({ antialias: !soft });
  renderer.setPixelRatio(soft ? 0.5 : window.devicePixelRatio);
  if (soft) $('bundle-info').textContent += `. Software WebGL (${soft}): antialiasing off, at most 20 draws a second.`;
  renderer.setSize(view.clientWidth, view.clientHeight);
  renderer.localClippingEnabled = true;
  viewer.drawNow = () => { renderer.render(scene3, camera); renderer.getContext().finish(); };  // for the bench
  renderer.setClearColor(0xffffff);
  view.appendChild(renderer.domElement);
  scene3 = new THREE.Scene();
  const [lo, hi] = [sc.box.slice(0, 3), sc.box.slice(3, 6)];
  const centre = new THREE.Vector3((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2);
  const diag = Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]);
  camera = new THREE.PerspectiveCamera(40, view.clientWidth / view.clientHeight, diag / 100, diag * 20);
  camera.up.set(0, -1, 0);
  camera.position.set(centre.x + 0.9 * diag, centre.y - 0.6 * diag, centre.z - 1.1 * diag);
  controls = new OrbitControls(camera, renderer.domElement);
  controls.target.copy(centre);
  controls.update();
  controls.addEventListener('change', render);
  scene3.add(new THREE.AmbientLight(0xffffff, 1.2));
  const light = new THREE.DirectionalLight(0xffffff, 1.6);
  light.position.set(1, -1, -2);
  camera.add(light);
  scene3.add(camera);
  const axes = new THREE.AxesHelper(20);  // x red, y green, z blue (the needle), 20 mm
  axes.position.set(lo[0], lo[1], lo[2]);
  scene3.add(axes);

  nominal = new Float32Array(sc.surface_points);
  posAttr = new THREE.BufferAttribute(nominal.slice(), 3);
  colAttr = new THREE.BufferAttribute(new Float32Array(nominal.length).fill(0.2), 3);
  const list = $('regions');
  sc.regions.forEach((reg, r) => {
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', posAttr);
    g.setAttribute('color', colAttr);
    g.setIndex(reg.triangles);
    g.computeVertexNormals();
    const colour = COLOURS[reg.name] ?? PALETTE[r % PALETTE.length];
    const opacity = OPACITY[reg.name] ?? 0.55;
    const m = new THREE.MeshLambertMaterial({ color: colour, side: THREE.DoubleSide, transparent: true,
      opacity, depthWrite: false, vertexColors: false });
    const mesh = new THREE.Mesh(g, m);
    mesh.visible = !HIDDEN.has(reg.name);
    mesh.renderOrder = r;
    mesh.userData = { name: reg.name, colour };
    meshes.push(mesh);
    scene3.add(mesh);
    const row = document.createElement('div');
    row.className = 'region';
    row.innerHTML = `<input type="checkbox" ${mesh.visible ? 'checked' : ''} data-region="${reg.name}">` +
      `<span><span class="swatch" style="display:inline-block;background:#${colour.toString(16).padStart(6, '0')}">` +
      `</span> ${reg.name} <small>(${reg.triangles.length / 3})</small></span>` +
      `<input type="range" min="0" max="1" step="0.05" value="${opacity}" data-opacity="${reg.name}">`;
    list.appendChild(row);
    row.querySelector('[data-region]').addEventListener('change', (e) => { mesh.visible = e.target.checked; render(); });
    row.querySelector('[data-opacity]').addEventListener('input', (e) => {
      m.opacity = Number(e.target.value); m.depthWrite = m.opacity > 0.95; m.needsUpdate = true; render();
    });
  });

  const fixed = new THREE.BufferGeometry();
  fixed.setAttribute('position', new THREE.BufferAttribute(new Float32Array(sc.fixed_points), 3));
  const fixedPts = new THREE.Points(fixed, new THREE.PointsMaterial({ color: 0x1d3557, size: 1.5 }));
  scene3.add(fixedPts);
  $('show-fixed').addEventListener('change', (e) => { fixedPts.visible = e.target.checked; render(); });

  const hp = new Float32Array(sc.holes.length * 3), hc = new Float32Array(sc.holes.length * 3);
  sc.holes.forEach((h, i) => {
    hp.set([h.x, h.y, sc.entry_z], 3 * i);
    hc.set(h.over_target ? [0.85, 0.1, 0.1] : [0.55, 0.55, 0.55], 3 * i);
  });
  const hg = new THREE.BufferGeometry();
  hg.setAttribute('position', new THREE.BufferAttribute(hp, 3));
  hg.setAttribute('color', new THREE.BufferAttribute(hc, 3));
  const holePts = new THREE.Points(hg, new THREE.PointsMaterial({ size: 2.2, vertexColors: true }));
  scene3.add(holePts);
  $('show-holes').addEventListener('change', (e) => { holePts.visible = e.target.checked; render(); });
  const ray = new THREE.Raycaster();
  ray.params.Points.threshold = 1.5;
  renderer.domElement.addEventListener('click', (e) => {
    if (!holePts.visible) return;
    const rect = renderer.domElement.getBoundingClientRect();
    const p = new THREE.Vector2(((e.clientX - rect.left) / rect.width) * 2 - 1, -((e.clientY - rect.top) / rect.height) * 2 + 1);
    ray.setFromCamera(p, camera);
    const hit = ray.intersectObject(holePts)[0];
    if (hit) { $('hole').value = sc.holes[hit.index].name; selectHole(sc.holes[hit.index].name).catch(fail); }
  });

  const pg = new THREE.BufferGeometry();
  pg.setAttribute('position', new THREE.BufferAttribute(new Float32Array([
    lo[0], lo[1], 0, hi[0], lo[1], 0, hi[0], hi[1], 0, lo[0], hi[1], 0]), 3));
  planeLoop = new THREE.LineLoop(pg, new THREE.LineBasicMaterial({ color: 0x0077b6 }));
  planeLoop.visible = false;
  scene3.add(planeLoop);

  window.addEventListener('resize', () => {
    camera.aspect = view.clientWidth / view.clientHeight;
    camera.updateProjectionMatrix();
    renderer.setSize(view.clientWidth, view.clientHeight);
    render();
  });
}

function setClip() {
  const axis = $('clip-axis').value;
  for (const m of meshes) { m.material.clippingPlanes = axis === '' ? [] : [clip]; m.material.needsUpdate = true; }
  if (axis !== '') {
    const a = Number(axis), lo = sc.box[a], hi = sc.box[3 + a];
    const c = lo + Number($('clip-pos').value) * (hi - lo);
    const n = new THREE.Vector3(0, 0, 0).setComponent(a, $('clip-flip').checked ? -1 : 1);
    clip.set(n, $('clip-flip').checked ? c : -c);
  }
  render();
}

function applyState(st) {
  viewer.state = st;
  const mag = Number($('mag').value);
  const u = st.u, p = posAttr.array, col = colAttr.array;
  const byU = $('colour-u').checked;
  const top = Math.max(st.u_max_mm, 1e-3);
  for (let i = 0; i < nominal.length; i += 3) {
    p[i] = nominal[i] + mag * u[i]; p[i + 1] = nominal[i + 1] + mag * u[i + 1]; p[i + 2] = nominal[i + 2] + mag * u[i + 2];
    const c = colourOf(Math.hypot(u[i], u[i + 1], u[i + 2]) / top);
    col[i] = c[0]; col[i + 1] = c[1]; col[i + 2] = c[2];
  }
  posAttr.needsUpdate = true;
  colAttr.needsUpdate = true;
  for (const m of meshes) {
    m.geometry.computeVertexNormals();
    if (m.material.vertexColors !== byU) { m.material.vertexColors = byU; m.material.color.set(byU ? 0xffffff : m.userData.colour); m.material.needsUpdate = true; }
  }
  if (needleMesh) { scene3.remove(needleMesh); needleMesh.geometry.dispose(); needleMesh = null; }
  if (st.knots.length >= 6) {
    const pts = [];
    for (let i = 0; i < st.knots.length; i += 3) pts.push(new THREE.Vector3(st.knots[i], st.knots[i + 1], st.knots[i + 2]));
    const curve = new THREE.CatmullRomCurve3(pts);
    needleMesh = new THREE.Mesh(new THREE.TubeGeometry(curve, 4 * pts.length, sc.needle_diameter_mm / 2, 8),
      NEEDLE_MATERIAL);
    scene3.add(needleMesh);
  }
  $('depth-readout').textContent = st.depth.toFixed(2);
  $('axial').textContent = st.axial_force_N.toFixed(3);
  $('fnorm').textContent = Math.hypot(...st.force_N).toFixed(3);
  $('contacts').textContent = String(st.contacts);
  $('umax').textContent = st.u_max_mm.toFixed(3);
  $('legend-max').textContent = top.toFixed(3) + ' mm';
  $('stepms').textContent = st.step_ms_median == null ? '–' : st.step_ms_median.toFixed(2);
  if (st.events.length) {
    const ev = $('events');
    ev.textContent = st.events.join('\n') + (ev.textContent ? '\n' + ev.textContent : '');
  }
  $('status').dataset.seq = String(st.seq);
  drawPlot(st);
  render();
}

function drawPlot(st) {
  const cv = $('plot'), g = cv.getContext('2d'), W = cv.width, H = cv.height, L = 44, B = 28, T = 10, R = 10;
  g.clearRect(0, 0, W, H);
  const hist = st.history || [];
  const run = sc.run && sc.run.hole === hole ? sc.run : null;
  let fmax = 0.1, fmin = 0;
  for (const [, f] of hist) { fmax = Math.max(fmax, f); fmin = Math.min(fmin, f); }
  if (run) for (const f of run.axial_force_N) { fmax = Math.max(fmax, f); fmin = Math.min(fmin, f); }
  fmax *= 1.1;
  const X = (d) => L + (d / maxDepth) * (W - L - R - 12), Y = (f) => H - B - ((f - fmin) / (fmax - fmin)) * (H - B - T);
  g.strokeStyle = '#999'; g.fillStyle = '#333'; g.font = '11px system-ui'; g.lineWidth = 1;
  g.beginPath(); g.moveTo(L, T); g.lineTo(L, H - B); g.lineTo(W - R, H - B); g.stroke();
  for (let k = 0; k <= 4; k++) {
    const d = (maxDepth * k) / 4, f = fmin + ((fmax - fmin) * k) / 4;
    g.fillText(d.toFixed(0), X(d) - 6, H - B + 13);
    g.fillText(f.toFixed(2), 4, Y(f) + 4);
  }
  g.fillText('depth (mm)', W / 2 - 20, H - 3);
  g.save(); g.translate(10, H / 2 + 30); g.rotate(-Math.PI / 2); g.fillText('axial force (N)', 0, 0); g.restore();
  if (run) {
    g.strokeStyle = '#888'; g.setLineDash([4, 3]); g.beginPath();
    run.depth_mm.forEach((d, i) => (i ? g.lineTo(X(d), Y(run.axial_force_N[i])) : g.moveTo(X(d), Y(run.axial_force_N[i]))));
    g.stroke(); g.setLineDash([]);
  }
  g.strokeStyle = '#1f77b4'; g.lineWidth = 1.5; g.beginPath();
  hist.forEach(([d, f], i) => (i ? g.lineTo(X(d), Y(f)) : g.moveTo(X(d), Y(f))));
  g.stroke();
  g.fillStyle = '#d62728'; g.beginPath(); g.arc(X(st.depth), Y(st.axial_force_N), 4, 0, 2 * Math.PI); g.fill();
}

let history = [], epoch = -1;  // the current hole's (depth, axial force) points, as the server sent them

// A move's state, fetched (the history since what the page holds) but not yet shown.
async function fetchMove(depth, restart = false) {
  const t0 = performance.now();
  const q = `hole=${encodeURIComponent(hole)}&depth=${depth}&epoch=${epoch}&since=${history.length}`;
  const st = await (await api(`/api/move?${q}${restart ? '&restart=1' : ''}`)).json();
  if (st.epoch !== epoch || st.history_from !== history.length) history = history.slice(0, st.history_from);
  epoch = st.epoch;
  history = history.concat(st.history);
  st.history = history;
  viewer.stats.moves += 1;
  const t1 = performance.now();
  viewer.stats.moveMs.push(t1 - t0);
  moveTimes.push(t1);
  $('rate').textContent = String(rate(moveTimes));
  return st;
}

function show(st) {
  const t1 = performance.now();
  applyState(st);
  viewer.stats.applyMs.push(performance.now() - t1);
  requestTrus();
  return st;
}

async function move(depth, restart = false) { return show(await fetchMove(depth, restart)); }

// A sequence of depths (play): the next state is asked for before this one is shown, so the page's
// drawing overlaps the server's steps; still one move request in flight, in order.
async function playDepths(depths, each) {
  let next = depths.length ? fetchMove(depths[0]) : null;
  for (let i = 0; i < depths.length && playing; i++) {
    const st = await next;
    next = i + 1 < depths.length ? fetchMove(depths[i + 1]) : null;
    $('depth').value = String(depths[i]);
    show(st);
    if (each) each(st);
  }
  if (next) show(await next);  // stopped: the last state asked for is the simulator's
}

// the slider: one request in flight; the latest position wins
function requestMove(depth) {
  wanted = depth;
  if (moving) return;
  moving = true;
  (async () => {
    try {
      while (wanted !== null) { const d = wanted; wanted = null; await move(d); }
    } catch (e) { fail(e); } finally { moving = false; }
  })();
}

// TRUS frames: one request at a time, at most one every MIN_TRUS_MS (a frame costs the server 30-100 ms
// of a core that the moves and the drawing share on a small machine)
const MIN_TRUS_MS = 100;
let lastTrus = -1e9;
function requestTrus() {
  if (!sc.trus_planes.length || !$('trus-on').checked) return;
  if (trusBusy) { trusWanted = true; return; }
  trusBusy = true;
  (async () => {
    try {
      do {
        trusWanted = false;
        const wait = lastTrus + MIN_TRUS_MS - performance.now();
        if (wait > 0) await new Promise((ok) => setTimeout(ok, wait));
        lastTrus = performance.now();
        const follow = $('follow').checked;
        const z = follow ? '' : `?z=${sc.trus_planes[Number($('probe-z').value)]}`;
        const t0 = performance.now();
        const r = await api('/api/trus.png' + z);
        const blob = await r.blob();
        const url = URL.createObjectURL(blob);
        const img = $('trus');
        await new Promise((ok, bad) => { img.onload = ok; img.onerror = bad; img.src = url; });
        if (trusUrl) URL.revokeObjectURL(trusUrl);
        trusUrl = url;
        img.dataset.digest = r.headers.get('X-Trus-Digest');
        img.dataset.seq = r.headers.get('X-Trus-Seq');
        const pz = Number(r.headers.get('X-Trus-Z'));
        $('trus-z').textContent = pz.toFixed(2);
        $('trus-ms').textContent = Number(r.headers.get('X-Trus-Ms')).toFixed(0);
        viewer.stats.trus += 1;
        viewer.stats.trusMs.push(performance.now() - t0);
        trusTimes.push(performance.now());
        $('trus-rate').textContent = String(rate(trusTimes));
        planeLoop.position.z = pz; planeLoop.visible = true;
        if (follow) $('probe-z').value = String(sc.trus_planes.indexOf(sc.trus_planes.reduce((a, b) => (Math.abs(b - pz) < Math.abs(a - pz) ? b : a))));
        render();
      } while (trusWanted);
    } catch (e) { fail(e); } finally { trusBusy = false; }
  })();
}

async function selectHole(name) {
  playing = false;
  hole = name;
  maxDepth = (await (await api(`/api/maxdepth?hole=${encodeURIComponent(name)}`)).json()).max_depth;
  const s = $('depth');
  s.max = String(maxDepth); s.value = '0'; s.disabled = false;
  $('play').disabled = false; $('retract').disabled = false;
  $('events').textContent = '';
  await move(0);
}

async function play(depths) {
  if (playing) { playing = false; return; }
  playing = true;
  $('play').textContent = 'stop';
  try {
    await playDepths(depths);
  } finally { playing = false; $('play').textContent = 'play insertion'; }
}

function steps(from, to) {
  const h = Math.max(Number($('play-step').value) || 0.25, 0.01), out = [];
  const n = Math.max(1, Math.ceil(Math.abs(to - from) / h - 1e-9));
  for (let k = 1; k <= n; k++) out.push(from + ((to - from) * k) / n);
  return out;
}

async function main() {
  sc = await (await api('/api/scene')).json();
  $('bundle-info').textContent = `${sc.bundle}: ${sc.nodes} nodes, ${sc.tets} tets (${sc.element}), ` +
    `${sc.needle} needle, ${sc.contact} contact`;
  buildScene();
  const sel = $('hole');
  const holes = [...sc.holes].sort((a, b) => (b.over_target - a.over_target) || a.name.localeCompare(b.name, 'en', { numeric: true }));
  for (const h of holes) {
    const o = document.createElement('option');
    o.value = h.name; o.textContent = h.name + (h.over_target ? '' : ' (off target)');
    sel.appendChild(o);
  }
  sel.addEventListener('change', () => selectHole(sel.value).catch(fail));
  $('depth').addEventListener('input', (e) => { playing = false; requestMove(Number(e.target.value)); });
  $('play').addEventListener('click', () => play(steps(Number($('depth').value), maxDepth)).catch(fail));
  $('retract').addEventListener('click', () => play(steps(Number($('depth').value), 0)).catch(fail));
  $('mag').addEventListener('input', (e) => { $('mag-readout').textContent = e.target.value; if (viewer.state) applyState(viewer.state); });
  $('colour-u').addEventListener('change', () => { if (viewer.state) applyState(viewer.state); });
  for (const id of ['clip-axis', 'clip-pos', 'clip-flip']) $(id).addEventListener('input', setClip);
  $('trus-on').addEventListener('change', requestTrus);
  $('follow').addEventListener('change', (e) => { $('probe-z').disabled = e.target.checked; requestTrus(); });
  if (!sc.trus_planes.length) {
    for (const id of ['trus', 'trus-on', 'follow', 'probe-z']) $(id).disabled = true;
    $('trus').hidden = true;
    $('no-trus').hidden = false;
  }
  const pz = $('probe-z');
  pz.max = String(Math.max(sc.trus_planes.length - 1, 0));
  pz.addEventListener('input', requestTrus);
  if (sc.run) {
    $('run-row').hidden = false;
    $('play-run').textContent = `play the run (${sc.run.hole}, ${sc.run.depth_mm.length} steps)`;
    $('play-run').addEventListener('click', async () => {
      try {
        if (hole !== sc.run.hole) { sel.value = sc.run.hole; await selectHole(sc.run.hole); }
        await move(0, true);  // from outside the tissue, nothing in contact: as the run started
        $('events').textContent = '';
        const live = [];
        playing = true;
        await playDepths(sc.run.depth_mm, (st) => live.push(st.axial_force_N));
        playing = false;
        const diff = live.reduce((m, f, i) => Math.max(m, Math.abs(f - sc.run.axial_force_N[i])), 0);
        $('events').textContent = `replayed ${live.length} steps: largest |live - recorded| axial force ${diff.toExponential(2)} N\n` + $('events').textContent;
        viewer.runDifference = diff;
      } catch (e) { fail(e); }
    });
  }
  const first = sc.run ? sc.run.hole : (sc.holes.find((h) => h.name === 'D4') || holes[0]).name;
  sel.value = first;
  await selectHole(first);
  render();
  viewer.ready = true;
  $('status').textContent = 'ready';
  $('status').dataset.ready = '1';
}

main().catch((e) => { fail(e); console.error(e); });
