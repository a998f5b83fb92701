// The labelling page: frames, their masks from the server, and a person's correction strokes.
// Plain ES2020 in one file, no build step and nothing from another host (it must work offline).
// The HTTP interface is docs/annotate-page.md.
(() => {
  'use strict';

  const STATUSES = ['none', 'proposed', 'edited', 'reviewed', 'imported'];
  const DONE = new Set(['reviewed', 'imported']); // "unreviewed" is every other status
  const MAX_STROKE_POINTS = 300; // per stroke; longer drags are thinned, never cut short
  const MIN_SCALE = 0.05;
  const MAX_SCALE = 40;
  const LIST_REFRESH_MS = 15000; // how often the frame list is fetched anew (other tabs' writes)
  const IMAGE_CACHE = 64;

  const token = new URLSearchParams(location.search).get('token');
  const $ = (id) => document.getElementById(id);

  // -- HTTP ----------------------------------------------------------------------------------------

  let pending = 0; // requests in flight, images included

  class ApiError extends Error {
    constructor(status, body, text) {
      super((body && body.error) || text || `HTTP ${status}`);
      this.status = status;
      this.kind = (body && body.kind) || (status === 0 ? 'network' : 'http');
      this.body = body || {};
    }
  }

  function changePending(delta) {
    pending += delta;
    $('st-pending').textContent = pending > 0 ? `${pending} request${pending > 1 ? 's' : ''}…` : '';
  }

  async function api(method, path, body) {
    const headers = {};
    if (token) headers['X-Workbench-Token'] = token;
    if (body !== undefined) headers['Content-Type'] = 'application/json';
    changePending(+1);
    try {
      let response;
      try {
        response = await fetch(path, {
          method, headers, cache: 'no-store', credentials: 'same-origin',
          body: body === undefined ? undefined : JSON.stringify(body),
        });
      } catch (error) {
        throw new ApiError(0, null, `the server did not answer (${error.message})`);
      }
      const text = await response.text();
      let data = null;
      try { data = text ? JSON.parse(text) : null; } catch (_) { data = null; }
      if (!response.ok) throw new ApiError(response.status, data, text.slice(0, 200));
      return data;
    } finally {
      changePending(-1);
    }
  }

  // The cookie would do, but the token in the URL also works where cookies are blocked.
  function withToken(url) {
    if (!token) return url;
    const full = new URL(url, location.href);
    full.searchParams.set('token', token);
    return full.pathname + full.search;
  }

  const images = new Map(); // url -> Promise<HTMLImageElement>, least recently used first

  function loadImage(url) {
    if (images.has(url)) {
      const hit = images.get(url);
      images.delete(url);
      images.set(url, hit);
      return hit;
    }
    const promise = (async () => {
      const image = new Image();
      image.decoding = 'async';
      changePending(+1);
      try {
        image.src = withToken(url);
        await image.decode();
        return image;
      } catch (_) {
        images.delete(url);
        throw new ApiError(0, null, `could not load ${url.split('?')[0]}`);
      } finally {
        changePending(-1);
      }
    })();
    images.set(url, promise);
    while (images.size > IMAGE_CACHE) images.delete(images.keys().next().value);
    return promise;
  }

  // -- state ---------------------------------------------------------------------------------------

  const app = {
    session: null,
    frames: [], // FRAME_ITEMs in session order
    byIndex: new Map(), // index -> FRAME_ITEM
    states: new Map(), // index -> the last FRAME_STATE seen
    edits: new Map(), // index -> the frame's local strokes, undo/redo, write queue
    index: null,
    loadSeq: 0,
    maskVersion: 0,
    filters: new Set(STATUSES),
    settings: { label: 'free', radius: 6, opacity: 0.45, showMask: true, outline: false, layer: '', layerBlend: 0.8 },
  };

  const view = {
    scale: 1, tx: 0, ty: 0, fitted: true,
    image: null, overlay: null, layer: null, // decoded images on screen
    overlayUrl: null, layerUrl: null,
    shownStrokes: new Set(), // stroke keys the mask on screen was made from
    drawing: null, // the stroke being dragged
    pan: null, panMode: false, spaceHeld: false,
    cursor: null, // last pointer position over the canvas, CSS px
  };

  const strokeKey = (s) => `${s.label}|${+s.radius_px}|${s.points_xy.map((p) => `${+p[0]},${+p[1]}`).join(';')}`;
  const cleanStroke = (s) => ({ label: s.label, points_xy: s.points_xy.map((p) => [+p[0], +p[1]]), radius_px: +s.radius_px });
  const sameStrokes = (a, b) => a.length === b.length && a.every((s, k) => strokeKey(s) === strokeKey(b[k]));

  function edit(index) {
    let entry = app.edits.get(index);
    if (!entry) {
      const state = app.states.get(index);
      entry = { strokes: state ? state.strokes.map(cleanStroke) : [], undo: [], redo: [], ops: [], busy: false, conflict: null };
      app.edits.set(index, entry);
    }
    return entry;
  }

  // Strokes the person drew that the server's state (last seen) does not hold.
  function unsavedStrokes(index) {
    const entry = app.edits.get(index);
    const state = app.states.get(index);
    if (!entry) return [];
    const stored = new Set((state ? state.strokes : []).map(strokeKey));
    return entry.strokes.filter((s) => !stored.has(strokeKey(s)));
  }

  function hasUnsavedWork() {
    for (const [index, entry] of app.edits) {
      if (entry.busy || entry.ops.length || (entry.conflict && unsavedStrokes(index).length)) return true;
    }
    return false;
  }

  // -- the frame list ------------------------------------------------------------------------------

  const listItems = new Map(); // index -> <li>
  let firstTimeNs = 0;

  function buildFrameList() {
    const list = $('frame-list');
    list.textContent = '';
    listItems.clear();
    firstTimeNs = app.frames.length ? app.frames[0].time_ns : 0;
    const fragment = document.createDocumentFragment();
    for (const item of app.frames) {
      const li = document.createElement('li');
      li.dataset.index = item.index;
      li.id = `frame-${item.index}`;
      li.innerHTML = '<span class="bar"></span><span class="idx"></span><span class="st"></span><span class="t"></span>';
      li.querySelector('.idx').textContent = `#${String(item.index).padStart(4, '0')}`;
      li.querySelector('.t').textContent = `${((item.time_ns - firstTimeNs) / 1e9).toFixed(2)} s`;
      li.title = `Frame ${item.index}`;
      fragment.appendChild(li);
      listItems.set(item.index, li);
    }
    list.appendChild(fragment);
    for (const item of app.frames) updateListItem(item.index);
    updateCounts();
  }

  function updateListItem(index) {
    const li = listItems.get(index);
    const item = app.byIndex.get(index);
    if (!li || !item) return;
    const status = item.status || 'none';
    li.dataset.status = status;
    li.querySelector('.st').textContent = status;
    li.hidden = !app.filters.has(status);
    li.classList.toggle('current', index === app.index);
    const entry = app.edits.get(index);
    li.classList.toggle('busy', !!entry && (entry.busy || entry.ops.length > 0));
    li.classList.toggle('conflict', !!entry && !!entry.conflict);
  }

  function updateCounts() {
    const counts = Object.fromEntries(STATUSES.map((s) => [s, 0]));
    for (const item of app.frames) counts[item.status || 'none'] += 1;
    for (const label of document.querySelectorAll('#filters .filter')) {
      label.querySelector('.count').textContent = counts[label.dataset.status];
    }
    const done = counts.reviewed + counts.imported;
    const total = app.frames.length;
    $('frame-total').textContent = `(${total})`;
    $('progress-bar').style.width = total ? `${(100 * done) / total}%` : '0';
    $('progress-text').textContent = `${done} of ${total} reviewed or imported`;
  }

  function setItem(item) {
    const known = app.byIndex.get(item.index);
    if (!known) return;
    known.status = item.status;
    known.version = item.version;
    updateListItem(item.index);
    updateCounts();
  }

  // Next/previous walk the frames the filters show (all frames when the filters hide every one).
  function shownFrames() {
    const shown = app.frames.filter((f) => app.filters.has(f.status || 'none'));
    return shown.length ? shown : app.frames;
  }

  function step(direction) {
    const frames = shownFrames();
    if (!frames.length) return;
    const index = app.index;
    const candidate = direction > 0 ? frames.find((f) => f.index > index) : [...frames].reverse().find((f) => f.index < index);
    if (candidate) goTo(candidate.index);
    else flash(direction > 0 ? 'This is the last frame shown' : 'This is the first frame shown', 'info');
  }

  // The first frame after the current one (wrapping round) that is not reviewed or imported; with no
  // current frame, or with `fromCurrent`, the current (or first) frame counts too.
  function nextUnreviewed({ fromCurrent = false } = {}) {
    const n = app.frames.length;
    const here = app.frames.findIndex((f) => f.index === app.index);
    const start = here < 0 ? 0 : fromCurrent ? here : here + 1;
    for (let k = 0; k < n; k += 1) {
      const item = app.frames[(start + k) % n];
      if (!DONE.has(item.status) && (fromCurrent || item.index !== app.index)) return item.index;
    }
    return null;
  }

  function goNextUnreviewed() {
    const index = nextUnreviewed();
    if (index === null) flash('Every frame is reviewed', 'ok');
    else goTo(index);
  }

  async function refreshList() {
    const started = writesDone;
    try {
      const data = await api('GET', '/api/frames');
      for (const item of data.frames) {
        const seen = app.states.get(item.index);
        const entry = app.edits.get(item.index);
        const quiet = !entry || (!entry.busy && entry.ops.length === 0);
        // A write of ours that ended meanwhile explains any difference; only then is a change someone else's.
        if (seen && quiet && started === writesDone && seen.version !== item.version) {
          if (item.index === app.index) markStale(item.index, item);
          else app.states.delete(item.index); // fetched anew on the next visit
        }
        if (quiet && started === writesDone) setItem(item);
      }
    } catch (error) {
      if (error.kind === 'network') flash('The server does not answer', 'error');
    }
  }

  // -- frames: loading and showing -----------------------------------------------------------------

  async function goTo(index, { force = false } = {}) {
    if (!app.byIndex.has(index)) return;
    if (index === app.index && !force) return;
    const previous = app.index;
    app.index = index;
    const seq = ++app.loadSeq;
    if (previous !== null) updateListItem(previous);
    updateListItem(index);
    const li = listItems.get(index);
    if (li) li.scrollIntoView({ block: 'nearest' });
    history.replaceState(null, '', `${location.pathname}${location.search}#frame=${index}`);
    updateBanner();
    const cached = app.states.get(index);
    if (cached) updateStatusLine(cached);
    else updateStatusLine({ index, status: app.byIndex.get(index).status, version: app.byIndex.get(index).version });
    $('loading').hidden = false;
    try {
      const state = await api('GET', `/api/frames/${index}`);
      if (seq !== app.loadSeq) return false;
      return await receiveState(state, { fromServerRead: true });
    } catch (error) {
      if (seq === app.loadSeq) {
        $('loading').hidden = true;
        flash(`Frame ${index}: ${error.message}`, 'error');
      }
      return false;
    }
  }

  // A FRAME_STATE from the server: the new truth for that frame (the list item, status line, mask).
  // Resolves true once the current frame's mask of this state is on screen.
  async function receiveState(state, { fromServerRead = false } = {}) {
    const index = state.index;
    const before = app.states.get(index);
    const entry = app.edits.get(index);
    if (entry && fromServerRead && entry.conflict && entry.conflict.kind === 'stale' && !entry.busy) {
      // A fresh read is the reload a stale frame needs: its unsaved strokes are kept aside to apply or discard.
      const keep = unsavedStrokes(index);
      entry.conflict = null;
      entry.strokes = state.strokes.map(cleanStroke);
      entry.undo = [];
      entry.redo = [];
      entry.kept = keep.length ? (entry.kept || []).concat(keep) : entry.kept || null;
    }
    app.states.set(index, state);
    setItem({ index, status: state.status, version: state.version });
    if (entry && fromServerRead && !entry.busy && entry.ops.length === 0 && !entry.conflict) {
      // Nothing of ours waits to be written: a change made elsewhere simply replaces the local strokes.
      if (!sameStrokes(entry.strokes, state.strokes) || (before && before.version !== state.version)) {
        entry.strokes = state.strokes.map(cleanStroke);
        entry.undo = [];
        entry.redo = [];
      }
    }
    if (index === app.index) {
      updateStatusLine(state);
      updateBanner();
      updateLayerChoices(state);
      return showLayers(state);
    }
    return false;
  }

  // Draw `state`'s image, layer and mask once all are decoded, so that a frame's mask never lies over another's image.
  async function showLayers(state) {
    const seq = app.loadSeq;
    const maskUrl = app.settings.outline ? state.outline_url : state.mask_url;
    const layerUrl = app.settings.layer && state.layers ? state.layers[app.settings.layer] : null;
    $('loading').hidden = false;
    try {
      const [image, overlay, layer] = await Promise.all([
        loadImage(state.image_url),
        maskUrl ? loadImage(maskUrl) : null,
        layerUrl ? loadImage(layerUrl) : null,
      ]);
      // A later state of this frame, or another frame, may have arrived meanwhile: draw only the newest.
      if (seq !== app.loadSeq || app.index !== state.index || app.states.get(state.index) !== state) return false;
      const newSize = !view.image || view.image.naturalWidth !== image.naturalWidth || view.image.naturalHeight !== image.naturalHeight;
      view.image = image;
      view.overlay = overlay;
      view.layer = layer;
      view.overlayUrl = overlay ? maskUrl : null;
      view.layerUrl = layer ? layerUrl : null;
      view.shownStrokes = new Set(state.strokes.map(strokeKey));
      if (newSize || view.fitted) fitView();
      $('loading').hidden = true;
      render(); // now, not at the next animation frame: maskVersion counts masks actually drawn
      app.maskVersion += 1;
      return true;
    } catch (error) {
      if (seq === app.loadSeq) {
        $('loading').hidden = true;
        flash(`Frame ${state.index}: ${error.message}`, 'error');
      }
      return false;
    }
  }

  function updateLayerChoices(state) {
    const select = $('layer');
    const names = Object.keys(state.layers || {});
    const wanted = ['', ...names].join('\n');
    if (select.dataset.names !== wanted) {
      select.dataset.names = wanted;
      select.textContent = '';
      select.appendChild(new Option('Image', ''));
      for (const name of names) select.appendChild(new Option(layerTitle(name), name));
    }
    if (app.settings.layer && !names.includes(app.settings.layer)) app.settings.layer = '';
    select.value = app.settings.layer;
    $('layer-blend-box').hidden = !app.settings.layer;
  }

  function layerTitle(name) {
    if (name.startsWith('certainty:')) return `Certainty · ${name.slice('certainty:'.length)}`;
    return name.charAt(0).toUpperCase() + name.slice(1);
  }

  // -- writes: one queue per frame, never two requests in flight for one frame ---------------------

  let writesDone = 0; // counts finished writes, so a list fetched across one is not taken for someone else's change

  function enqueue(index, op) {
    const entry = edit(index);
    const last = entry.ops[entry.ops.length - 1];
    // Every strokes request sends the whole list as it is when sent: queued ones merge into one.
    if (!(op.kind === 'strokes' && last && last.kind === 'strokes')) entry.ops.push(op);
    updateListItem(index);
    pump(index);
  }

  async function pump(index) {
    const entry = edit(index);
    if (entry.busy || entry.conflict || entry.ops.length === 0) return;
    const op = entry.ops.shift();
    const state = app.states.get(index);
    if (!state) { entry.ops.unshift(op); return; } // written once the frame's state is known
    let path;
    const body = { expected_version: state.version };
    if (op.kind === 'strokes') {
      if (sameStrokes(entry.strokes, state.strokes) && !op.always) { updateListItem(index); pump(index); return; }
      path = `/api/frames/${index}/strokes`;
      body.strokes = entry.strokes.map((s) => ({ frame: index, ...s }));
      body.replace = !!op.replace;
    } else if (op.kind === 'accept') {
      path = `/api/frames/${index}/accept`;
    } else {
      path = `/api/frames/${index}/previous`;
      body.replace = !!op.replace;
    }
    entry.busy = true;
    updateListItem(index);
    try {
      const answer = await api('POST', path, body);
      entry.busy = false;
      writesDone += 1;
      receiveState(answer);
      flash(savedText(op, answer), 'ok');
    } catch (error) {
      entry.busy = false;
      writesDone += 1;
      await handleWriteError(index, op, error);
    }
    updateListItem(index);
    pump(index);
  }

  function savedText(op, state) {
    const what = op.kind === 'accept' ? 'accepted' : op.kind === 'previous' ? 'started from the previous mask' : 'saved';
    return `Frame ${state.index} ${what} (v${state.version})`;
  }

  async function handleWriteError(index, op, error) {
    const entry = edit(index);
    if (error.kind === 'stale') {
      entry.ops = []; // the person decides after seeing the other change; their strokes stay
      markStale(index, error.body.current);
      return;
    }
    if (error.kind === 'protected') {
      const status = (app.states.get(index) || {}).status || 'reviewed';
      const question = op.kind === 'previous'
        ? `Frame ${index} is ${status}; replace its mask by the previous frame's?`
        : `Frame ${index} is ${status}; replace its mask by your correction?`;
      if (await ask(question)) {
        entry.ops.unshift({ ...op, replace: true, always: true });
      } else {
        // Keep the reviewed mask: the strokes it refused are taken back.
        const state = app.states.get(index);
        if (op.kind === 'strokes' && state) {
          entry.strokes = state.strokes.map(cleanStroke);
          entry.ops = entry.ops.filter((o) => o.kind !== 'strokes');
          entry.undo = [];
          entry.redo = [];
        }
        flash(`Frame ${index} kept as it was`, 'info');
        if (index === app.index) draw();
      }
      return;
    }
    if (error.kind === 'no_previous') {
      flash(`Frame ${index}: no earlier frame has a mask to start from`, 'error');
      return;
    }
    // Anything else (a refused stroke, a server error, no answer): keep the strokes, offer to try again.
    entry.ops = [];
    entry.conflict = { kind: 'error', message: error.message, op };
    flash(`Frame ${index}: ${error.message}`, 'error');
    if (index === app.index) { updateBanner(); draw(); }
  }

  function markStale(index, current) {
    const entry = edit(index);
    entry.conflict = { kind: 'stale', current: current || null };
    if (current) setItem(current); // the list shows what the frame is now; the page's base stays the old state
    updateListItem(index);
    if (index === app.index) updateBanner();
    flash(`Frame ${index} was changed elsewhere`, 'error');
  }

  // Reload a stale frame: the server's state becomes the base; the person's unsaved strokes are kept aside.
  async function reloadStale(index) {
    try {
      const state = await api('GET', `/api/frames/${index}`);
      receiveState(state, { fromServerRead: true });
      flash(`Frame ${index} reloaded (v${state.version})`, 'info');
    } catch (error) {
      flash(`Frame ${index}: ${error.message}`, 'error');
    }
  }

  function applyKept(index) {
    const entry = edit(index);
    if (!entry.kept) return;
    entry.undo.push(entry.strokes.slice());
    entry.redo = [];
    entry.strokes = entry.strokes.concat(entry.kept);
    entry.kept = null;
    updateBanner();
    draw();
    enqueue(index, { kind: 'strokes' });
  }

  function discardKept(index) {
    edit(index).kept = null;
    updateBanner();
    draw();
  }

  function retryFailed(index) {
    const entry = edit(index);
    const failed = entry.conflict;
    entry.conflict = null;
    updateBanner();
    enqueue(index, failed && failed.op ? failed.op : { kind: 'strokes' });
  }

  function dropFailed(index) {
    const entry = edit(index);
    const state = app.states.get(index);
    entry.conflict = null;
    if (state) entry.strokes = state.strokes.map(cleanStroke);
    entry.undo = [];
    entry.redo = [];
    updateBanner();
    draw();
  }

  function updateBanner() {
    const banner = $('banner');
    const actions = $('banner-actions');
    actions.textContent = '';
    const index = app.index;
    const entry = index === null ? null : app.edits.get(index);
    const button = (id, text, handler, primary) => {
      const b = document.createElement('button');
      b.id = id;
      b.textContent = text;
      if (primary) b.className = 'primary';
      b.addEventListener('click', () => { handler(); b.blur(); });
      actions.appendChild(b);
    };
    banner.classList.remove('error');
    if (entry && entry.conflict && entry.conflict.kind === 'stale') {
      const n = unsavedStrokes(index).length;
      $('banner-text').textContent = `Frame ${index} was changed elsewhere (another tab or server); reload it.`
        + (n ? ` Your ${n} unsaved stroke${n > 1 ? 's are' : ' is'} kept.` : '');
      button('banner-reload', 'Reload', () => reloadStale(index), true);
    } else if (entry && entry.conflict && entry.conflict.kind === 'error') {
      banner.classList.add('error');
      $('banner-text').textContent = `Frame ${index} was not saved: ${entry.conflict.message}`;
      button('banner-retry', 'Try again', () => retryFailed(index), true);
      button('banner-discard', 'Discard my change', () => dropFailed(index));
    } else if (entry && entry.kept) {
      const n = entry.kept.length;
      $('banner-text').textContent = `Frame ${index} reloaded. ${n} stroke${n > 1 ? 's' : ''} of yours ${n > 1 ? 'were' : 'was'} not saved.`;
      button('banner-apply', n > 1 ? 'Apply them' : 'Apply it', () => applyKept(index), true);
      button('banner-discard', 'Discard', () => discardKept(index));
    } else {
      banner.hidden = true;
      return;
    }
    banner.hidden = false;
  }

  // -- actions -------------------------------------------------------------------------------------

  function canEdit(index) {
    const entry = edit(index);
    if (entry.conflict) {
      flash(entry.conflict.kind === 'stale' ? `Reload frame ${index} first` : `Frame ${index} has an unsaved change: try again or discard it`, 'error');
      return false;
    }
    return true;
  }

  function setStrokes(index, strokes) {
    const entry = edit(index);
    entry.undo.push(entry.strokes.slice());
    entry.redo = [];
    entry.strokes = strokes;
    draw();
    updateStrokeCount();
    enqueue(index, { kind: 'strokes' });
  }

  function addStroke(index, stroke) {
    const entry = edit(index);
    if (entry.conflict) {
      // Held locally, never lost: sent once the person has reloaded and applies them.
      entry.strokes.push(stroke);
      draw();
      updateBanner();
      flash(entry.conflict.kind === 'stale' ? `Stroke kept locally: reload frame ${index} first` : 'Stroke kept locally', 'error');
      return;
    }
    setStrokes(index, entry.strokes.concat([stroke]));
  }

  function undo() {
    const index = app.index;
    if (index === null || !canEdit(index)) return;
    const entry = edit(index);
    if (!entry.undo.length) { flash('Nothing to undo', 'info'); return; }
    entry.redo.push(entry.strokes);
    entry.strokes = entry.undo.pop();
    afterHistoryMove(index);
  }

  function redo() {
    const index = app.index;
    if (index === null || !canEdit(index)) return;
    const entry = edit(index);
    if (!entry.redo.length) { flash('Nothing to redo', 'info'); return; }
    entry.undo.push(entry.strokes);
    entry.strokes = entry.redo.pop();
    afterHistoryMove(index);
  }

  function afterHistoryMove(index) {
    draw();
    updateStrokeCount();
    enqueue(index, { kind: 'strokes' });
  }

  function clearStrokes() {
    const index = app.index;
    if (index === null || !canEdit(index)) return;
    if (!edit(index).strokes.length) { flash('No strokes to remove', 'info'); return; }
    setStrokes(index, []);
  }

  function accept({ thenNext = false } = {}) {
    const index = app.index;
    if (index === null || !canEdit(index)) return;
    enqueue(index, { kind: 'accept' });
    if (thenNext) {
      // The frame counts as reviewed already: the accept is queued behind any stroke of it.
      const item = app.byIndex.get(index);
      const status = item.status;
      item.status = 'reviewed';
      const next = nextUnreviewed();
      item.status = status;
      if (next === null) flash('Every frame is reviewed', 'ok');
      else goTo(next);
    }
  }

  function startFromPrevious() {
    const index = app.index;
    if (index === null || !canEdit(index)) return;
    enqueue(index, { kind: 'previous' });
  }

  // -- view: transform and drawing -----------------------------------------------------------------

  const canvas = $('canvas');
  const ctx = canvas.getContext('2d');
  let drawQueued = false;

  function imageSize() {
    if (view.image) return [view.image.naturalWidth, view.image.naturalHeight];
    const shape = app.session ? app.session.shape : [1, 1];
    return [shape[1], shape[0]];
  }

  function fitView() {
    const [w, h] = imageSize();
    const cw = canvas.clientWidth;
    const ch = canvas.clientHeight;
    if (!cw || !ch) return;
    const margin = 16;
    view.scale = Math.max(MIN_SCALE, Math.min((cw - 2 * margin) / w, (ch - 2 * margin) / h));
    view.tx = (cw - w * view.scale) / 2;
    view.ty = (ch - h * view.scale) / 2;
    view.fitted = true;
    updateZoomText();
  }

  function zoomAt(factor, cx, cy) {
    const scale = Math.min(MAX_SCALE, Math.max(MIN_SCALE, view.scale * factor));
    const ix = (cx - view.tx) / view.scale;
    const iy = (cy - view.ty) / view.scale;
    view.scale = scale;
    view.tx = cx - ix * scale;
    view.ty = cy - iy * scale;
    view.fitted = false;
    updateZoomText();
    draw();
  }

  function zoomCentre(factor) {
    zoomAt(factor, canvas.clientWidth / 2, canvas.clientHeight / 2);
  }

  function updateZoomText() {
    $('st-zoom').textContent = `${Math.round(view.scale * 100)}%`;
  }

  const toImage = (cx, cy) => [(cx - view.tx) / view.scale, (cy - view.ty) / view.scale];
  const toCanvas = (x, y) => [x * view.scale + view.tx, y * view.scale + view.ty];

  function resizeCanvas() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth * dpr));
    const h = Math.max(1, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h) {
      canvas.width = w;
      canvas.height = h;
    }
    if (view.fitted) fitView();
    draw();
  }

  function draw() {
    if (drawQueued) return;
    drawQueued = true;
    requestAnimationFrame(() => { drawQueued = false; render(); });
  }

  function render() {
    const dpr = window.devicePixelRatio || 1;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (!view.image) return;
    const [w, h] = imageSize();
    ctx.setTransform(dpr * view.scale, 0, 0, dpr * view.scale, dpr * view.tx, dpr * view.ty);
    // Zoomed in, pixels stay sharp squares: a person corrects single pixels there.
    ctx.imageSmoothingEnabled = view.scale < 2;
    ctx.shadowColor = 'rgba(0,0,0,0.6)';
    ctx.shadowBlur = 12;
    ctx.fillStyle = '#000';
    ctx.fillRect(0, 0, w, h);
    ctx.shadowBlur = 0;
    ctx.drawImage(view.image, 0, 0, w, h);
    if (view.layer) {
      ctx.globalAlpha = app.settings.layerBlend;
      ctx.drawImage(view.layer, 0, 0, w, h);
    }
    if (view.overlay && app.settings.showMask) {
      ctx.globalAlpha = app.settings.outline ? Math.max(app.settings.opacity, 0.7) : app.settings.opacity;
      ctx.drawImage(view.overlay, 0, 0, w, h);
    }
    ctx.globalAlpha = 1;
    drawStrokes();
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    drawBrushCursor();
  }

  const LABEL_COLOURS = { free: '61,220,132', not_free: '255,92,92' };

  function strokePath(stroke) {
    ctx.beginPath();
    const points = stroke.points_xy;
    ctx.moveTo(points[0][0], points[0][1]);
    if (points.length === 1) ctx.lineTo(points[0][0] + 0.01, points[0][1]);
    for (let k = 1; k < points.length; k += 1) ctx.lineTo(points[k][0], points[k][1]);
  }

  // Strokes the mask on screen already reflects: faint, with their centre line; strokes still on their way:
  // strong; strokes kept aside after a reload (not in the frame until applied): dashed.
  function drawStrokes() {
    const index = app.index;
    const entry = index === null ? null : app.edits.get(index);
    const strokes = entry ? entry.strokes.slice() : [];
    if (view.drawing) strokes.push(view.drawing);
    ctx.lineCap = 'round';
    ctx.lineJoin = 'round';
    for (const stroke of strokes) {
      if (!stroke.points_xy.length) continue;
      const colour = LABEL_COLOURS[stroke.label];
      const shown = stroke !== view.drawing && view.shownStrokes.has(strokeKey(stroke));
      strokePath(stroke);
      ctx.strokeStyle = `rgba(${colour},${shown ? 0.16 : 0.55})`;
      ctx.lineWidth = 2 * stroke.radius_px;
      ctx.stroke();
      ctx.strokeStyle = shown ? `rgba(${colour},0.9)` : 'rgba(255,255,255,0.85)';
      ctx.lineWidth = 1.5 / view.scale;
      ctx.stroke();
    }
    for (const stroke of (entry && entry.kept) || []) {
      strokePath(stroke);
      ctx.setLineDash([4 / view.scale, 4 / view.scale]);
      ctx.strokeStyle = `rgba(${LABEL_COLOURS[stroke.label]},0.35)`;
      ctx.lineWidth = 2 * stroke.radius_px;
      ctx.stroke();
      ctx.strokeStyle = '#fff';
      ctx.lineWidth = 1.5 / view.scale;
      ctx.stroke();
      ctx.setLineDash([]);
    }
  }

  function drawBrushCursor() {
    if (!view.cursor || view.pan || panActive()) return;
    const [cx, cy] = view.cursor;
    const r = app.settings.radius * view.scale;
    const label = view.drawing ? view.drawing.label : app.settings.label;
    ctx.beginPath();
    ctx.arc(cx, cy, Math.max(r, 1), 0, 2 * Math.PI);
    ctx.lineWidth = 3;
    ctx.strokeStyle = 'rgba(0,0,0,0.7)';
    ctx.stroke();
    ctx.lineWidth = 1.5;
    ctx.strokeStyle = `rgb(${LABEL_COLOURS[label]})`;
    ctx.stroke();
    ctx.beginPath();
    ctx.moveTo(cx - 3, cy); ctx.lineTo(cx + 3, cy);
    ctx.moveTo(cx, cy - 3); ctx.lineTo(cx, cy + 3);
    ctx.lineWidth = 1;
    ctx.strokeStyle = '#fff';
    ctx.stroke();
  }

  // -- pointer: brush strokes, panning, zoom -------------------------------------------------------

  const panActive = () => view.panMode || view.spaceHeld;
  const otherLabel = (label) => (label === 'free' ? 'not_free' : 'free');

  function canvasPoint(event) {
    const rect = canvas.getBoundingClientRect();
    return [event.clientX - rect.left, event.clientY - rect.top];
  }

  function clampToImage([x, y]) {
    const [w, h] = imageSize();
    const round = (v) => Math.round(v * 10) / 10;
    return [round(Math.min(w - 1, Math.max(0, x))), round(Math.min(h - 1, Math.max(0, y)))];
  }

  // Points closer than half the radius to the last kept one add nothing; past the cap, every other point goes.
  function addPoint(stroke, point, { last = false } = {}) {
    const points = stroke.points_xy;
    const previous = points[points.length - 1];
    const spacing = Math.max(1, stroke.radius_px / 2) * stroke.thinning;
    const d = Math.hypot(point[0] - previous[0], point[1] - previous[1]);
    if (d < (last ? 1 : spacing)) return;
    points.push(point);
    if (points.length > MAX_STROKE_POINTS) {
      const end = points[points.length - 1];
      stroke.points_xy = points.filter((_, k) => k % 2 === 0);
      if (stroke.points_xy[stroke.points_xy.length - 1] !== end) stroke.points_xy.push(end);
      stroke.thinning *= 2;
    }
  }

  canvas.addEventListener('pointerdown', (event) => {
    if (!view.image || app.index === null) return;
    const point = canvasPoint(event);
    view.cursor = point;
    if (event.button === 1 || (event.button === 0 && panActive())) {
      event.preventDefault();
      view.pan = { id: event.pointerId, x: point[0], y: point[1] };
      canvas.setPointerCapture(event.pointerId);
      $('view').classList.add('panning');
      draw();
      return;
    }
    if (event.button !== 0 && event.button !== 2) return;
    if (view.drawing) return;
    const [x, y] = toImage(...point);
    const [w, h] = imageSize();
    if (x < -0.5 || y < -0.5 || x > w - 0.5 || y > h - 0.5) return; // strokes start on the image
    event.preventDefault();
    const label = event.button === 0 ? app.settings.label : otherLabel(app.settings.label);
    view.drawing = { label, points_xy: [clampToImage([x, y])], radius_px: app.settings.radius, thinning: 1, id: event.pointerId, frame: app.index };
    canvas.setPointerCapture(event.pointerId);
    draw();
  });

  canvas.addEventListener('pointermove', (event) => {
    const point = canvasPoint(event);
    view.cursor = point;
    if (view.pan && event.pointerId === view.pan.id) {
      view.tx += point[0] - view.pan.x;
      view.ty += point[1] - view.pan.y;
      view.pan.x = point[0];
      view.pan.y = point[1];
      view.fitted = false;
    } else if (view.drawing && event.pointerId === view.drawing.id) {
      const events = event.getCoalescedEvents ? event.getCoalescedEvents() : [event];
      for (const e of events.length ? events : [event]) addPoint(view.drawing, clampToImage(toImage(...canvasPoint(e))));
    }
    updateCursorText();
    draw();
  });

  function endPointer(event, cancelled) {
    if (view.pan && event.pointerId === view.pan.id) {
      view.pan = null;
      $('view').classList.remove('panning');
      draw();
      return;
    }
    const stroke = view.drawing;
    if (!stroke || event.pointerId !== stroke.id) return;
    view.drawing = null;
    if (cancelled || stroke.frame !== app.index) { draw(); return; }
    addPoint(stroke, clampToImage(toImage(...canvasPoint(event))), { last: true });
    addStroke(stroke.frame, { label: stroke.label, points_xy: stroke.points_xy, radius_px: stroke.radius_px });
  }

  canvas.addEventListener('pointerup', (event) => endPointer(event, false));
  canvas.addEventListener('pointercancel', (event) => endPointer(event, true));
  canvas.addEventListener('pointerleave', () => { view.cursor = null; updateCursorText(); draw(); });
  canvas.addEventListener('contextmenu', (event) => event.preventDefault());
  canvas.addEventListener('auxclick', (event) => event.preventDefault()); // no middle-click paste or scroll

  canvas.addEventListener('wheel', (event) => {
    event.preventDefault();
    const unit = event.deltaMode === 1 ? 16 : event.deltaMode === 2 ? 400 : 1;
    const [cx, cy] = canvasPoint(event);
    zoomAt(Math.exp(-event.deltaY * unit * 0.0015), cx, cy);
  }, { passive: false });

  function updateCursorText() {
    const out = $('st-cursor');
    if (!view.cursor || !view.image) { out.textContent = ''; return; }
    const [x, y] = toImage(...view.cursor);
    const [w, h] = imageSize();
    out.textContent = x >= 0 && y >= 0 && x < w && y < h ? `x ${Math.floor(x)}  y ${Math.floor(y)}` : '';
  }

  // -- controls ------------------------------------------------------------------------------------

  function setLabel(label) {
    app.settings.label = label;
    $('label-free').setAttribute('aria-checked', String(label === 'free'));
    $('label-not-free').setAttribute('aria-checked', String(label !== 'free'));
    $('legend-left').textContent = label === 'free' ? 'free' : 'not free';
    $('legend-right').textContent = label === 'free' ? 'not free' : 'free';
    draw();
  }

  function setRadius(radius) {
    const slider = $('radius');
    const r = Math.min(+slider.max, Math.max(+slider.min, Math.round(radius)));
    app.settings.radius = r;
    slider.value = String(r);
    $('radius-value').textContent = String(r);
    draw();
  }

  function stepRadius(direction) {
    const r = app.settings.radius;
    setRadius(direction > 0 ? Math.max(r + 1, r * 1.2) : Math.min(r - 1, r / 1.2));
  }

  function setOpacity(value) {
    app.settings.opacity = value;
    $('opacity').value = String(value);
    $('opacity-value').textContent = `${Math.round(value * 100)}%`;
    draw();
  }

  function setShowMask(on) {
    app.settings.showMask = on;
    $('show-mask').checked = on;
    draw();
  }

  function setOutline(on) {
    app.settings.outline = on;
    $('outline').checked = on;
    const state = app.states.get(app.index);
    if (state) showLayers(state);
  }

  function setLayer(name) {
    app.settings.layer = name;
    $('layer').value = name;
    $('layer-blend-box').hidden = !name;
    const state = app.states.get(app.index);
    if (state) showLayers(state);
    flash(name ? `Layer: ${layerTitle(name)}` : 'Layer: image', 'info');
  }

  function cycleLayer(direction) {
    const state = app.states.get(app.index);
    const names = ['', ...Object.keys((state && state.layers) || {})];
    const k = names.indexOf(app.settings.layer);
    setLayer(names[(k + direction + names.length) % names.length]);
  }

  function setPanMode(on) {
    view.panMode = on;
    $('pan-mode').setAttribute('aria-pressed', String(on));
    $('view').classList.toggle('pan-ready', panActive());
    draw();
  }

  function updateStatusLine(state) {
    const item = app.byIndex.get(state.index);
    const position = app.frames.findIndex((f) => f.index === state.index) + 1;
    $('st-frame').textContent = `Frame ${state.index}`;
    $('frame-counter').textContent = `${position} / ${app.frames.length}`;
    $('st-time').textContent = state.time_utc ? state.time_utc.replace('T', ' ').replace('Z', ' UTC') : '–';
    const status = state.status || (item && item.status) || 'none';
    const badge = $('st-status');
    badge.textContent = status + (state.saved === false ? ' (unsaved proposal)' : '');
    badge.dataset.status = status;
    $('st-version').textContent = `v${state.version === null || state.version === undefined ? '–' : state.version}`;
    $('st-free').textContent = typeof state.free_fraction === 'number' ? `${(100 * state.free_fraction).toFixed(1)}% free` : '';
    const decided = state.decided_by || '–';
    $('st-decided').textContent = `decided by: ${decided}`;
    $('st-decided').title = decided;
    document.title = `Frame ${state.index} · ${app.session ? app.session.session : ''} · workbench`;
    updateStrokeCount();
  }

  function updateStrokeCount() {
    const entry = app.index === null ? null : app.edits.get(app.index);
    const state = app.states.get(app.index);
    const n = entry ? entry.strokes.length : state ? state.strokes.length : 0;
    $('st-strokes').textContent = `${n} stroke${n === 1 ? '' : 's'}`;
    $('undo').disabled = !entry || !entry.undo.length;
    $('redo').disabled = !entry || !entry.redo.length;
  }

  let flashTimer = null;
  function flash(text, kind = 'info') {
    const message = $('message');
    message.textContent = text;
    message.className = `message ${kind}`;
    clearTimeout(flashTimer);
    flashTimer = setTimeout(() => message.classList.add('faded'), kind === 'error' ? 8000 : 3000);
  }

  // -- overlays: help and the in-page confirmation -------------------------------------------------

  function setHelp(open) {
    $('help').hidden = !open;
  }

  let answer = null; // the pending confirmation's resolve
  function ask(question) {
    $('confirm-text').textContent = question;
    $('confirm').hidden = false;
    $('confirm-yes').focus();
    return new Promise((resolve) => {
      answer = (yes) => {
        answer = null;
        $('confirm').hidden = true;
        resolve(yes);
      };
    });
  }

  // -- keyboard ------------------------------------------------------------------------------------

  function onKey(event) {
    const target = event.target;
    if (target instanceof HTMLSelectElement || (target instanceof HTMLInputElement && target.type === 'text')) return;
    const key = event.key;
    // A focused button keeps its own Enter and Space (the banner's and dialog's actions).
    if (target instanceof HTMLButtonElement && (key === 'Enter' || key === ' ') && !answer) return;
    const ctrl = event.ctrlKey || event.metaKey;
    if (answer) {
      if (key === 'Escape') { event.preventDefault(); answer(false); }
      else if (key === 'Enter') { event.preventDefault(); answer(true); }
      return;
    }
    if (!$('help').hidden) {
      if (key === 'Escape' || key === '?' || key === 'h' || key === 'H') { event.preventDefault(); setHelp(false); }
      return;
    }
    if (key === ' ') {
      event.preventDefault();
      if (!view.spaceHeld) { view.spaceHeld = true; $('view').classList.add('pan-ready'); draw(); }
      return;
    }
    let handled = true;
    if (ctrl) {
      const k = key.toLowerCase();
      if (k === 'z' && event.shiftKey) redo();
      else if (k === 'z') undo();
      else if (k === 'y') redo();
      else handled = false; // the browser's own shortcuts stay
    } else if (event.altKey) {
      handled = false;
    } else {
      switch (key) {
        case 'ArrowRight': case 'n': case 'N': step(+1); break;
        case 'ArrowLeft': case 'p': case 'P': step(-1); break;
        case 'u': case 'U': goNextUnreviewed(); break;
        case 'a': case 'Enter': if (!event.repeat) accept(); break;
        case 'A': if (!event.repeat) accept({ thenNext: true }); break;
        case 'f': case 'F': setLabel(otherLabel(app.settings.label)); break;
        case '[': stepRadius(-1); break;
        case ']': stepRadius(+1); break;
        case 'z': undo(); break;
        case 'y': case 'Y': redo(); break;
        case 'Z': redo(); break;
        case 'c': case 'C': clearStrokes(); break;
        case 's': case 'S': if (!event.repeat) startFromPrevious(); break;
        case 'm': case 'M': setShowMask(!app.settings.showMask); break;
        case 'o': case 'O': setOutline(!app.settings.outline); break;
        case 'l': cycleLayer(+1); break;
        case 'L': cycleLayer(-1); break;
        case '+': case '=': zoomCentre(1.25); break;
        case '-': case '_': zoomCentre(1 / 1.25); break;
        case '0': fitView(); draw(); break;
        case '?': case 'h': case 'H': setHelp(true); break;
        case 'Escape': if (view.panMode) setPanMode(false); else handled = false; break;
        default: handled = false;
      }
    }
    if (handled) event.preventDefault();
  }

  window.addEventListener('keydown', onKey);
  window.addEventListener('keyup', (event) => {
    if (event.key === ' ') {
      view.spaceHeld = false;
      $('view').classList.toggle('pan-ready', panActive());
      draw();
    }
  });
  window.addEventListener('blur', () => { view.spaceHeld = false; $('view').classList.toggle('pan-ready', panActive()); });

  // -- wiring --------------------------------------------------------------------------------------

  function wire() {
    const click = (id, handler) => $(id).addEventListener('click', (event) => { handler(event); event.currentTarget.blur(); });
    click('prev', () => step(-1));
    click('next', () => step(+1));
    click('next-unreviewed', goNextUnreviewed);
    click('accept', () => accept());
    click('accept-next', () => accept({ thenNext: true }));
    click('from-previous', startFromPrevious);
    click('label-free', () => setLabel('free'));
    click('label-not-free', () => setLabel('not_free'));
    click('undo', undo);
    click('redo', redo);
    click('clear', clearStrokes);
    click('zoom-in', () => zoomCentre(1.25));
    click('zoom-out', () => zoomCentre(1 / 1.25));
    click('zoom-fit', () => { fitView(); draw(); });
    click('pan-mode', () => setPanMode(!view.panMode));
    click('help-button', () => setHelp(true));
    click('help-close', () => setHelp(false));
    $('help').addEventListener('click', (event) => { if (event.target === $('help')) setHelp(false); });
    click('confirm-yes', () => answer && answer(true));
    click('confirm-no', () => answer && answer(false));

    // Sliders and the select give the keyboard back once used, so that arrows and letters keep their meaning.
    const settle = (element) => element.addEventListener('change', () => element.blur());
    $('radius').addEventListener('input', (e) => setRadius(+e.target.value));
    $('opacity').addEventListener('input', (e) => setOpacity(+e.target.value));
    $('layer-blend').addEventListener('input', (e) => { app.settings.layerBlend = +e.target.value; draw(); });
    $('show-mask').addEventListener('change', (e) => setShowMask(e.target.checked));
    $('outline').addEventListener('change', (e) => setOutline(e.target.checked));
    $('layer').addEventListener('change', (e) => setLayer(e.target.value));
    for (const id of ['radius', 'opacity', 'layer-blend', 'show-mask', 'outline', 'layer']) settle($(id));

    $('frame-list').addEventListener('click', (event) => {
      const li = event.target.closest('li');
      if (li) goTo(+li.dataset.index);
    });
    for (const box of document.querySelectorAll('#filters input')) {
      box.addEventListener('change', () => {
        if (box.checked) app.filters.add(box.value); else app.filters.delete(box.value);
        for (const item of app.frames) updateListItem(item.index);
        box.blur();
      });
    }

    new ResizeObserver(resizeCanvas).observe($('view'));
    window.addEventListener('focus', refreshList);
    setInterval(() => { if (document.visibilityState === 'visible') refreshList(); }, LIST_REFRESH_MS);
    window.addEventListener('beforeunload', (event) => {
      if (hasUnsavedWork()) { event.preventDefault(); event.returnValue = ''; }
    });
  }

  function frameFromHash() {
    const match = /frame=(\d+)/.exec(location.hash);
    return match ? Number(match[1]) : null;
  }

  async function start() {
    wire();
    setLabel('free');
    setRadius(app.settings.radius);
    setOpacity(app.settings.opacity);
    try {
      const session = await api('GET', '/api/session');
      app.session = session;
      app.frames = session.frames.map((f) => ({ ...f, status: f.status || 'none' }));
      app.byIndex = new Map(app.frames.map((f) => [f.index, f]));
      $('session-name').textContent = session.session;
      $('session-name').title = `${session.session} — store ${session.store}`;
      buildFrameList();
      resizeCanvas();
      if (!app.frames.length) {
        flash('The session has no frames', 'error');
        return;
      }
      const wanted = frameFromHash();
      const first = app.byIndex.has(wanted) ? wanted : (nextUnreviewed({ fromCurrent: true }) ?? app.frames[0].index);
      // Ready once the first frame's mask is on screen.
      if (!(await goTo(first, { force: true }))) throw new Error(`frame ${first} could not be shown`);
    } catch (error) {
      const banner = $('banner');
      banner.hidden = false;
      banner.classList.add('error');
      $('banner-text').textContent = error.status === 403
        ? 'The server refused this page: open the address it printed, with its ?token=…'
        : `Could not load the session: ${error.message}`;
      throw error;
    }
  }

  const ready = start();
  ready.catch(() => {}); // shown in the banner; tests see the rejection through workbench.ready

  window.workbench = {
    state: () => {
      const state = app.states.get(app.index) || {};
      const entry = app.edits.get(app.index);
      return {
        index: app.index,
        status: state.status ?? null,
        version: state.version ?? null,
        maskVersion: app.maskVersion,
        pending,
        queued: [...app.edits.values()].reduce((n, e) => n + e.ops.length, 0), // writes waiting their turn
        strokes: entry ? entry.strokes.length : (state.strokes || []).length,
        conflict: entry && entry.conflict ? entry.conflict.kind : null,
        maskUrl: state.mask_url ?? null,
      };
    },
    ready,
    // Image pixel (x = column, y = row) to the page's client coordinates, for tests that move the mouse.
    toClient: (x, y) => {
      const rect = canvas.getBoundingClientRect();
      const [cx, cy] = toCanvas(x, y);
      return [rect.left + cx, rect.top + cy];
    },
    view: () => ({ scale: view.scale, tx: view.tx, ty: view.ty }),
    // What is on screen: the mask (or outline) and layer images' URLs, and whether the mask is shown.
    shown: () => ({ overlay: view.overlayUrl, layer: view.layerUrl, mask: app.settings.showMask && !!view.overlay }),
  };
})();
