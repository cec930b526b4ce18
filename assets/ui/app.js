// The playground page: reads the model from GET /v1/model, sends the form as the same
// POST /v1/generate (format glb) a user would send, plays the answer, and shows timings, the
// curl command and the API's errors.
import { Viewer, colormapGradient } from './viewer.js';

const $ = (id) => document.getElementById(id);
const UNIT_TO_MM = { mm: 1, cm: 10, m: 1000 };
// A body larger than this is not inlined into the curl command (it goes to request.json).
const CURL_INLINE_MAX = 2000;

const state = {
  model: null,
  neutral: null, // { name, text, vertices }
  lastBody: null,
  lastGlb: null,
  busy: false,
};

const viewer = new Viewer($('view'), { onFrame: showFrame });
// for the browser test and for poking at it from the console
window.fc4dfsViewer = viewer;
$('legend').querySelector('.legend-bar').style.background = colormapGradient();

function apiKey() {
  return $('api-key').value.trim();
}

function headers(json) {
  const h = {};
  if (json) h['Content-Type'] = 'application/json';
  const key = apiKey();
  if (key) h.Authorization = `Bearer ${key}`;
  return h;
}

// The API's error JSON as one line: the message, with the field named.
async function apiError(response) {
  let text = await response.text();
  try {
    const { error } = JSON.parse(text);
    if (error && error.message) {
      return `${error.message}${error.field ? ` (field: ${error.field})` : ''} [${response.status} ${error.type}]`;
    }
  } catch { /* not JSON: fall through */ }
  text = text.trim().slice(0, 300);
  return `HTTP ${response.status}${text ? `: ${text}` : ''}`;
}

function say(text, kind = 'info') {
  const box = $('message');
  box.textContent = text;
  box.className = `message ${kind}`;
  box.dataset.kind = kind;
}

function setPlaceholder(text, isError = false) {
  const p = $('placeholder');
  p.textContent = text;
  p.hidden = !text;
  p.classList.toggle('error', isError);
}

// --- the model --------------------------------------------------------------------------

async function connect() {
  say('Reading the model…');
  let response;
  try {
    response = await fetch('v1/model', { headers: headers(false) });
  } catch (e) {
    say(`Cannot reach the server: ${e.message}`, 'error');
    return;
  }
  if (response.status === 401) {
    say(`${await apiError(response)}. Enter the server's API key and press Connect.`, 'error');
    setPlaceholder('This server needs an API key (top left).', true);
    $('api-key').focus();
    return;
  }
  if (response.status === 503) {
    say('The model is still loading; trying again in a second…');
    setTimeout(connect, 1000);
    return;
  }
  if (!response.ok) {
    say(await apiError(response), 'error');
    return;
  }
  const model = await response.json();
  state.model = model;
  if (apiKey()) sessionStorage.setItem('fc4dfs-api-key', apiKey());
  fillModel(model);
  say(`Connected: ${model.labels.length} labels, up to ${model.max_frames} frames.`);
  if (!viewer.mesh) setPlaceholder('Pick an expression and press Generate.');
}

function option(value, text = value) {
  const o = document.createElement('option');
  o.value = value;
  o.textContent = text;
  return o;
}

function fillModel(model) {
  $('model-name').textContent = `model ${model.name} · ${model.vertex_count} vertices · units ${model.units}`;
  const label = $('label');
  const previous = label.value;
  label.replaceChildren(...model.labels.map((l) => option(l, l.replaceAll('_', ' '))));
  if (model.labels.includes(previous)) label.value = previous;
  const mix = $('mix-label');
  mix.replaceChildren(option('', 'none'), ...model.labels.map((l) => option(l, l.replaceAll('_', ' '))));
  const profile = $('profile');
  profile.replaceChildren(...model.profiles.map((p) => option(p)));
  const limits = model.limits || {};
  Object.assign($('frames'), { min: limits.min_frames ?? 2, max: model.max_frames });
  Object.assign($('fps'), { min: model.fps_min, max: model.fps_max });
  if (limits.intensity_min !== undefined) {
    Object.assign($('intensity'), { min: limits.intensity_min, max: limits.intensity_max });
  }
  const rigs = (model.rigs || []).map((r) => r.name);
  const rig = $('rig');
  const rigText = { vertex: 'vertex (a morph target per frame)', arkit: 'arkit (52 blendshapes + curves)' };
  rig.replaceChildren(...(rigs.length ? rigs : ['vertex']).map((r) => option(r, rigText[r] || r)));
  const curves = model.formats.includes('arkit');
  $('download-csv').dataset.available = model.formats.includes('livelink-csv');
  $('download-arkit').dataset.available = curves;
  for (const id of ['label', 'mix-label', 'mix-weight', 'profile', 'rig', 'generate']) $(id).disabled = false;
  fillControls(model);
  updateNeutralInfo();
  updateDownloads();
}

// --- the request ----------------------------------------------------------------------

// `label` as a name, or as a mix `{first: 1 - w, second: w}` when a second label is chosen.
function labelField() {
  const first = $('label').value;
  const second = $('mix-label').value;
  if (!second || second === first) return first;
  const w = Number($('mix-weight').value);
  return { [first]: Number((1 - w).toFixed(2)), [second]: w };
}

// A file and message name for a request's label (a mix: its labels joined by `+`).
function labelName(label) {
  return typeof label === 'string' ? label : Object.keys(label).join('+');
}

function requestBody(format) {
  const body = { label: labelField(), profile: $('profile').value };
  if ($('length-kind').value === 'duration') body.duration = Number($('duration').value);
  else body.frames = Number($('frames').value);
  body.fps = Number($('fps').value);
  body.intensity = Number($('intensity').value);
  if ($('rig').value && $('rig').value !== 'vertex') body.rig = $('rig').value;
  Object.assign(body, controlFields());
  const neutral = neutralField();
  if (neutral) body.neutral = neutral;
  body.format = format;
  return body;
}

// --- the controls (only for a model whose /v1/model has `controls`) -------------------

const TIMING_PARTS = ['onset', 'apex', 'offset'];

// The controls the form sets: a field left empty is not sent (the server then uses the
// training mean, or a draw with the seed). A partly filled timing is sent as it is, so the
// server's 422 names what is missing.
function controlFields() {
  if (!state.model || !state.model.controls) return {};
  const out = {};
  const filled = TIMING_PARTS.filter((k) => $(`ctl-${k}`).value.trim() !== '');
  if (filled.length) {
    out.timing = {};
    for (const k of filled) out.timing[k] = Number($(`ctl-${k}`).value);
  }
  if ($('ctl-asymmetry').value.trim() !== '') out.asymmetry = Number($('ctl-asymmetry').value);
  if ($('ctl-seed').value.trim() !== '') out.seed = Number($('ctl-seed').value);
  return out;
}

// The placeholders show the chosen profile's training mean.
function updateControlHints() {
  const controls = state.model && state.model.controls;
  if (!controls) return;
  const stats = controls.profiles.find((p) => p.profile === $('profile').value) || controls.profiles[0];
  if (!stats) return;
  for (const k of TIMING_PARTS) $(`ctl-${k}`).placeholder = stats.mean.timing[k].toFixed(2);
  $('ctl-asymmetry').placeholder = stats.mean.asymmetry.toFixed(2);
  $('ctl-seed').placeholder = 'none';
}

function fillControls(model) {
  const controls = model.controls;
  $('controls-fieldset').hidden = !controls;
  if (!controls) return;
  const accepted = controls.accepted || {};
  if (accepted.asymmetry_min !== undefined) {
    Object.assign($('ctl-asymmetry'), { min: accepted.asymmetry_min, max: accepted.asymmetry_max });
  }
  if (controls.seed) $('ctl-seed').title = controls.seed;
  if (accepted.timing) for (const k of TIMING_PARTS) $(`ctl-${k}`).title = accepted.timing;
  updateControlHints();
}

function neutralMode() {
  const mode = $('neutral-mode').value;
  if (mode !== 'auto' || !state.neutral) return mode;
  const expected = state.model ? state.model.vertex_count : null;
  return state.neutral.vertices === expected ? 'obj' : 'mesh';
}

function neutralField() {
  if (!state.neutral) return null;
  return neutralMode() === 'obj'
    ? { obj: state.neutral.text }
    : { mesh: { obj: state.neutral.text } };
}

function updateNeutralInfo() {
  const info = $('neutral-info');
  if (!state.neutral) {
    info.textContent = 'using the template';
    $('neutral-clear').disabled = true;
    return;
  }
  const expected = state.model ? state.model.vertex_count : '?';
  const how = neutralMode() === 'obj' ? 'sent as neutral.obj (template topology)' : 'sent as neutral.mesh.obj (any topology)';
  info.textContent = `${state.neutral.name}: ${state.neutral.vertices} vertices (template: ${expected}); ${how}`;
  $('neutral-clear').disabled = false;
}

async function readNeutral(file) {
  const text = await file.text();
  const vertices = text.split('\n').filter((l) => /^v\s/.test(l)).length;
  state.neutral = { name: file.name, text, vertices };
  updateNeutralInfo();
}

function shellQuote(s) {
  return `'${s.replaceAll("'", "'\\''")}'`;
}

// The curl command that sends `body` (the key stays a placeholder).
function curlCommand(body) {
  const url = new URL('v1/generate', document.baseURI).href;
  const json = JSON.stringify(body);
  const parts = ['curl -sS', shellQuote(url), "-H 'Content-Type: application/json'"];
  if (apiKey()) parts.push('-H "Authorization: Bearer $FC4DFS_API_KEY"');
  parts.push(json.length <= CURL_INLINE_MAX ? `--data ${shellQuote(json)}` : '--data-binary @request.json');
  const extension = { glb: 'glb', 'livelink-csv': 'csv' }[body.format] || 'json';
  parts.push(`-o ${labelName(body.label)}.${extension}`);
  return { text: parts.join(' \\\n  '), inline: json.length <= CURL_INLINE_MAX };
}

function showCurl(body) {
  state.curlBody = body;
  const { text, inline } = curlCommand(body);
  $('curl').textContent = text;
  $('copy-curl').disabled = false;
  $('download-body').hidden = inline;
  $('download-body').disabled = inline;
}

function ms(x) {
  return `${Math.round(x)} ms`;
}

function resetTiming() {
  for (const id of ['t-first-byte', 't-total', 't-first-frame', 't-size']) $(id).textContent = '…';
}

async function generate(event) {
  event.preventDefault();
  if (state.busy || !state.model) return;
  const form = $('request-form');
  if (!form.reportValidity()) return;
  const started = performance.now();
  const body = requestBody('glb');
  state.lastBody = body;
  showCurl(body);
  setBusy(true);
  resetTiming();
  document.body.dataset.state = 'generating';
  say(`Generating ${labelName(body.label)}…`);
  try {
    const response = await fetch('v1/generate', {
      method: 'POST', headers: headers(true), body: JSON.stringify(body),
    });
    const firstByte = performance.now();
    $('t-first-byte').textContent = ms(firstByte - started);
    if (!response.ok) throw new ApiFailure(await apiError(response));
    const buffer = await response.arrayBuffer();
    const total = performance.now();
    $('t-total').textContent = ms(total - started);
    $('t-size').textContent = `${(buffer.byteLength / 1024).toFixed(0)} KB`;
    state.lastGlb = new Blob([buffer], { type: 'model/gltf-binary' });
    const shown = viewer.firstFrameShown();
    const { frames } = await viewer.load(buffer, {
      fps: body.fps, unitToMm: UNIT_TO_MM[state.model.units] ?? 1,
    });
    setPlaceholder('');
    $('legend-max').textContent = `${viewer.maxMagnitudeMm.toFixed(1)} mm`;
    preparePlayback(frames);
    const firstFrame = (await shown) - started;
    $('t-first-frame').textContent = ms(firstFrame);
    document.body.dataset.firstFrameMs = String(Math.round(firstFrame));
    document.body.dataset.state = 'playing';
    say(`${labelName(body.label)}: ${frames} frames at ${body.fps} fps.`);
  } catch (e) {
    for (const id of ['t-total', 't-first-frame', 't-size']) $(id).textContent = '–';
    document.body.dataset.state = 'error';
    const text = e instanceof ApiFailure ? e.message : `The answer could not be shown: ${e.message}`;
    say(text, 'error');
    if (!viewer.mesh) setPlaceholder(text, true);
  } finally {
    setBusy(false);
    updateDownloads();
  }
}

class ApiFailure extends Error {}

function setBusy(busy) {
  state.busy = busy;
  $('generate').disabled = busy;
  $('generate').textContent = busy ? 'Generating…' : 'Generate';
  $('request-form').setAttribute('aria-busy', String(busy));
}

function updateDownloads() {
  const ready = !!state.lastBody && !state.busy;
  $('download-glb').disabled = !state.lastGlb || state.busy;
  for (const id of ['download-csv', 'download-arkit']) {
    $(id).disabled = !ready || $(id).dataset.available !== 'true';
    $(id).title = $(id).dataset.available === 'true' ? '' : 'this model has no ARKit rig';
  }
}

function saveBlob(blob, name) {
  const url = URL.createObjectURL(blob);
  const a = document.createElement('a');
  a.href = url;
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
}

// Re-send the last request in another format and save the answer.
async function downloadAs(format, extension) {
  if (!state.lastBody) return;
  const body = { ...state.lastBody, format };
  delete body.rig;
  showCurl(body);
  say(`Requesting ${format}…`);
  try {
    const response = await fetch('v1/generate', {
      method: 'POST', headers: headers(true), body: JSON.stringify(body),
    });
    if (!response.ok) throw new Error(await apiError(response));
    saveBlob(await response.blob(), `${labelName(body.label)}.${extension}`);
    say(`Saved ${labelName(body.label)}.${extension}.`);
  } catch (e) {
    say(e.message, 'error');
  }
}

// --- playback -------------------------------------------------------------------------

function preparePlayback(frames) {
  const scrub = $('scrub');
  scrub.max = String(Math.max(frames - 1, 0));
  scrub.value = '0';
  scrub.disabled = false;
  $('play').disabled = false;
  setPlaying(true);
}

function setPlaying(playing) {
  if (playing) viewer.play(); else viewer.pause();
  $('play').textContent = playing ? 'Pause' : 'Play';
  $('play').setAttribute('aria-pressed', String(playing));
}

let shownFrame = -1;
function showFrame(frame) {
  if (frame === shownFrame) return;
  shownFrame = frame;
  $('frame-counter').textContent = `frame ${frame + 1} / ${viewer.frames}`;
  $('frame-counter').dataset.frame = String(frame);
  if (viewer.playing) $('scrub').value = String(frame);
}

// --- wiring ---------------------------------------------------------------------------

function wire() {
  $('api-key').value = sessionStorage.getItem('fc4dfs-api-key') || '';
  $('connect').addEventListener('click', connect);
  $('api-key').addEventListener('keydown', (e) => { if (e.key === 'Enter') { e.preventDefault(); connect(); } });
  $('request-form').addEventListener('submit', generate);
  $('length-kind').addEventListener('change', () => {
    const duration = $('length-kind').value === 'duration';
    $('frames-field').hidden = duration;
    $('duration-field').hidden = !duration;
  });
  const intensity = () => { $('intensity-value').textContent = Number($('intensity').value).toFixed(2); };
  $('intensity').addEventListener('input', intensity);
  intensity();
  $('neutral-file').addEventListener('change', async () => {
    const file = $('neutral-file').files[0];
    if (file) await readNeutral(file);
  });
  $('neutral-mode').addEventListener('change', updateNeutralInfo);
  $('profile').addEventListener('change', updateControlHints);
  $('mix-weight').addEventListener('input', () => {
    $('mix-weight-value').textContent = Number($('mix-weight').value).toFixed(2);
  });
  $('ctl-seed-new').addEventListener('click', () => {
    $('ctl-seed').value = String(Math.floor(Math.random() * 1e9));
  });
  $('ctl-clear').addEventListener('click', () => {
    for (const id of ['ctl-onset', 'ctl-apex', 'ctl-offset', 'ctl-asymmetry', 'ctl-seed']) $(id).value = '';
  });
  $('neutral-clear').addEventListener('click', () => {
    state.neutral = null;
    $('neutral-file').value = '';
    updateNeutralInfo();
  });
  $('play').addEventListener('click', () => setPlaying(!viewer.playing));
  $('scrub').addEventListener('input', () => {
    setPlaying(false);
    viewer.seekFrame(Number($('scrub').value));
  });
  $('wireframe').addEventListener('change', () => viewer.setWireframe($('wireframe').checked));
  $('colour').addEventListener('change', () => {
    const displacement = $('colour').value === 'displacement';
    viewer.setColourMode($('colour').value);
    $('legend').hidden = !displacement;
    $('legend-max').textContent = `${viewer.maxMagnitudeMm.toFixed(1)} mm`;
  });
  $('reset-view').addEventListener('click', () => viewer.frame());
  $('download-glb').addEventListener('click', () => {
    if (state.lastGlb) saveBlob(state.lastGlb, `${state.lastBody.label}.glb`);
  });
  $('download-csv').addEventListener('click', () => downloadAs('livelink-csv', 'csv'));
  $('download-arkit').addEventListener('click', () => downloadAs('arkit', 'arkit.json'));
  $('copy-curl').addEventListener('click', async () => {
    try {
      await navigator.clipboard.writeText($('curl').textContent);
      say('Copied the curl command.');
    } catch {
      say('The browser refused the clipboard; select the command and copy it.', 'error');
    }
  });
  $('download-body').addEventListener('click', () => {
    if (state.curlBody) saveBlob(new Blob([JSON.stringify(state.curlBody)], { type: 'application/json' }), 'request.json');
  });
}

wire();
connect();
