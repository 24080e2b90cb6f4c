// EchoTrack page: a camera or a video file, spoken (or written) queries, WS /v1/stream, boxes drawn live.
// The protocol is docs/protocol.md. Frames go as JPEG, one in flight: the next frame is captured only
// after the previous one's `tracks` (or `error`) arrived, so the newest camera image is always the one sent.
// What the page received and drew is in `window.echotrack.state` (read by tests/browser).
"use strict";

(() => {
  const PALETTE = ["#ff5c5c", "#3ddc84", "#4da3ff", "#ffb020", "#d36cff", "#00d4d4", "#ff7ac8", "#c8e640"];
  const SAMPLE_RATE = 16000; // the WAV the page encodes: 16 kHz mono 16-bit PCM
  const MAX_RECORD_S = 30; // the service's default longest query
  const MAX_SIDE = 960; // frames are scaled down to this longest side before JPEG encoding
  const KEPT_FRAMES = 500; // frames whose results and drawings stay in `state`
  const SERVER_FORMATS = /\.(wav|flac|ogg|mp3)$/i; // audio files sent as they are; others are decoded here
  const TOKEN = /^[!#$%&'*+.^_`|~0-9A-Za-z-]+$/; // what a WebSocket subprotocol entry may hold

  const $ = (id) => document.getElementById(id);
  const ui = {};
  for (const id of ["model-line", "key-form", "api-key", "source-camera", "source-file", "camera-row", "camera-select",
    "file-row", "video-file", "speed", "audio-queries", "record", "record-time", "audio-file", "text-form",
    "query-text", "query-list", "start", "stop", "stage", "video", "overlay", "status", "events", "error"]) {
    ui[id.replace(/-(\w)/g, (_, c) => c.toUpperCase())] = $(id);
  }

  const state = {
    model: null, needsKey: false, streaming: false, connected: false,
    queries: [], // {n, label, colour, status: waiting|added|failed, queryId, durationS, payload, error}
    frames: {}, // frame index -> the `tracks` message's results
    drawn: null, // {frame, width, height (the frame's), scale (canvas pixels per frame pixel), boxes: [...]}
    drawnFrames: [], sent: 0, processed: 0, dropped: 0, errors: [], pageErrors: [], queryAdded: [],
    latencyMs: null, roundTripMs: null, fps: 0, recordingS: 0, end: null, closed: null,
  };
  window.echotrack = { state };

  let apiKey = "";
  let queryCount = 0;
  let run = null; // the stream: {ws, inflight, pending, doneTimes, media, stopping}
  let recorder = null;
  const grab = document.createElement("canvas");

  // ---- small helpers ------------------------------------------------------------------------------------
  const say = (text) => { ui.events.textContent = text; };
  const fail = (text) => { ui.error.textContent = text; if (text) state.pageErrors.push(text); };
  const headers = () => (apiKey ? { "X-API-Key": apiKey } : {});
  const audioMode = () => !state.model || state.model.query_kind !== "text";

  function toBase64(bytes) {
    return new Promise((resolve, reject) => {
      const reader = new FileReader();
      reader.onload = () => resolve(String(reader.result).split(",", 2)[1]);
      reader.onerror = () => reject(reader.error);
      reader.readAsDataURL(new Blob([bytes]));
    });
  }

  function wavBytes(samples, rate) { // Float32Array in [-1, 1] -> 16-bit PCM mono WAV
    const view = new DataView(new ArrayBuffer(44 + 2 * samples.length));
    const text = (at, s) => { for (let i = 0; i < s.length; i++) view.setUint8(at + i, s.charCodeAt(i)); };
    text(0, "RIFF"); view.setUint32(4, 36 + 2 * samples.length, true); text(8, "WAVE");
    text(12, "fmt "); view.setUint32(16, 16, true); view.setUint16(20, 1, true); view.setUint16(22, 1, true);
    view.setUint32(24, rate, true); view.setUint32(28, 2 * rate, true); view.setUint16(32, 2, true);
    view.setUint16(34, 16, true); text(36, "data"); view.setUint32(40, 2 * samples.length, true);
    for (let i = 0; i < samples.length; i++) {
      const v = Math.max(-1, Math.min(1, samples[i]));
      view.setInt16(44 + 2 * i, v < 0 ? v * 0x8000 : v * 0x7fff, true);
    }
    return new Uint8Array(view.buffer);
  }

  async function resample(samples, rate) { // to SAMPLE_RATE with WebAudio's own resampler
    if (rate === SAMPLE_RATE) return samples;
    const offline = new OfflineAudioContext(1, Math.max(1, Math.round(samples.length * SAMPLE_RATE / rate)), SAMPLE_RATE);
    const buffer = offline.createBuffer(1, samples.length, rate);
    buffer.copyToChannel(samples, 0);
    const source = offline.createBufferSource();
    source.buffer = buffer;
    source.connect(offline.destination);
    source.start();
    return (await offline.startRendering()).getChannelData(0);
  }

  function mono(buffer) { // an AudioBuffer's channels averaged
    const out = new Float32Array(buffer.length);
    for (let c = 0; c < buffer.numberOfChannels; c++) {
      const data = buffer.getChannelData(c);
      for (let i = 0; i < out.length; i++) out[i] += data[i] / buffer.numberOfChannels;
    }
    return out;
  }

  // ---- the service --------------------------------------------------------------------------------------
  async function loadModel() {
    let response;
    try {
      response = await fetch("v1/model", { headers: headers() });
    } catch (err) {
      ui.modelLine.textContent = "The service does not answer.";
      fail(`Cannot reach the service: ${err.message}`);
      return;
    }
    if (response.status === 401) {
      state.needsKey = true;
      ui.keyForm.hidden = false;
      ui.modelLine.textContent = "This server needs an API key.";
      if (apiKey) fail("Wrong API key."); else ui.apiKey.focus();
      return;
    }
    if (response.status === 503) {
      ui.modelLine.textContent = "The model is loading…";
      setTimeout(loadModel, 1000 * Number(response.headers.get("Retry-After") || 1));
      return;
    }
    if (!response.ok) { fail(`GET /v1/model answered ${response.status}`); return; }
    state.model = await response.json();
    ui.keyForm.hidden = true;
    fail("");
    const [h, w] = state.model.image_hw;
    ui.modelLine.textContent = `Model ${state.model.config_name}: ${audioMode() ? "spoken" : "written"} queries, ` +
      `frames resized to ${w}×${h}.`;
    ui.audioQueries.hidden = !audioMode();
    ui.textForm.hidden = audioMode();
  }

  // ---- queries ------------------------------------------------------------------------------------------
  function addQuery(label, payload) {
    const used = new Set(state.queries.map((q) => q.colour));
    const colour = PALETTE.find((c) => !used.has(c)) || PALETTE[queryCount % PALETTE.length];
    const query = { n: ++queryCount, label, colour, status: "waiting", queryId: null, durationS: null, payload, error: null };
    state.queries.push(query);
    if (run && state.connected) sendQuery(query);
    renderQueries();
  }

  function sendQuery(query) {
    query.status = "waiting";
    run.pending.push(query);
    run.ws.send(JSON.stringify({ type: "query", ...query.payload }));
  }

  function removeQuery(query) {
    state.queries = state.queries.filter((q) => q !== query);
    if (run && state.connected && query.queryId && !state.queries.some((q) => q.queryId === query.queryId)) {
      run.ws.send(JSON.stringify({ type: "remove_query", query_id: query.queryId }));
    }
    renderQueries();
    say(`Query ${query.n} removed.`);
  }

  function renderQueries() {
    ui.queryList.replaceChildren(...state.queries.map((q) => {
      const item = document.createElement("li");
      const swatch = document.createElement("span");
      swatch.className = "swatch";
      swatch.style.background = q.colour;
      const name = document.createElement("span");
      name.textContent = `Query ${q.n}: ${q.label}`;
      const status = document.createElement("span");
      status.className = "query-state";
      status.textContent = q.status === "added" ? `tracked${q.durationS != null ? `, ${q.durationS.toFixed(2)} s` : ""}`
        : q.status === "failed" ? `refused: ${q.error}` : (run ? "sending…" : "sent when tracking starts");
      const remove = document.createElement("button");
      remove.type = "button";
      remove.className = "small";
      remove.textContent = "Remove";
      remove.setAttribute("aria-label", `Remove query ${q.n}`);
      remove.addEventListener("click", () => removeQuery(q));
      item.append(swatch, name, status, remove);
      return item;
    }));
  }

  const colourOf = (queryId) => (state.queries.find((q) => q.queryId === queryId) || { colour: "#ffffff" }).colour;

  async function startRecording() {
    const stream = await navigator.mediaDevices.getUserMedia(
      { audio: { channelCount: 1, echoCancellation: false, noiseSuppression: false, autoGainControl: false } });
    const context = new AudioContext();
    await context.resume();
    const source = context.createMediaStreamSource(stream);
    const node = context.createScriptProcessor(4096, 1, 1);
    recorder = { stream, context, source, node, chunks: [], samples: 0 };
    state.recordingS = 0;
    node.onaudioprocess = (event) => {
      if (!recorder) return;
      recorder.chunks.push(new Float32Array(event.inputBuffer.getChannelData(0)));
      recorder.samples += event.inputBuffer.length;
      state.recordingS = recorder.samples / context.sampleRate;
      ui.recordTime.textContent = `${state.recordingS.toFixed(1)} s`;
      if (state.recordingS >= MAX_RECORD_S) stopRecording();
    };
    source.connect(node);
    node.connect(context.destination); // a ScriptProcessor runs only while connected; it outputs silence
    ui.record.setAttribute("aria-pressed", "true");
    ui.record.textContent = "Stop recording";
    say("Recording: speak the query, then press Stop recording.");
  }

  async function stopRecording() {
    const rec = recorder;
    recorder = null;
    rec.source.disconnect();
    rec.node.disconnect();
    rec.stream.getTracks().forEach((t) => t.stop());
    const rate = rec.context.sampleRate;
    await rec.context.close();
    ui.record.setAttribute("aria-pressed", "false");
    ui.record.textContent = "Record query";
    const samples = new Float32Array(rec.samples);
    let at = 0;
    for (const chunk of rec.chunks) { samples.set(chunk, at); at += chunk.length; }
    const wav = wavBytes(await resample(samples, rate), SAMPLE_RATE);
    addQuery("microphone", { audio_b64: await toBase64(wav) });
    say(`Recorded ${(rec.samples / rate).toFixed(1)} s.`);
  }

  async function addAudioFile(file) {
    let bytes = new Uint8Array(await file.arrayBuffer());
    if (!SERVER_FORMATS.test(file.name)) { // e.g. webm or m4a from a phone: decode here, send WAV
      const decoded = await new OfflineAudioContext(1, 1, SAMPLE_RATE).decodeAudioData(bytes.buffer);
      bytes = wavBytes(mono(decoded), SAMPLE_RATE);
    }
    addQuery(file.name, { audio_b64: await toBase64(bytes) });
  }

  // ---- the video ----------------------------------------------------------------------------------------
  async function openSource() {
    const video = ui.video;
    if (ui.sourceFile.checked) {
      const file = ui.videoFile.files[0];
      if (!file) throw new Error("Choose a video file first.");
      video.srcObject = null;
      video.src = URL.createObjectURL(file);
      video.loop = false;
      await new Promise((resolve, reject) => {
        video.onloadedmetadata = resolve;
        video.onerror = () => reject(new Error(`This browser cannot play ${file.name}.`));
      });
      return null; // played once the stream is ready, from its start
    }
    if (!navigator.mediaDevices) throw new Error("The camera needs https:// or http://localhost; choose a video file.");
    const deviceId = ui.cameraSelect.value;
    const media = await navigator.mediaDevices.getUserMedia({ video: deviceId ? { deviceId: { exact: deviceId } } : true });
    video.removeAttribute("src");
    video.srcObject = media;
    await video.play();
    listCameras();
    return media;
  }

  async function listCameras() {
    const devices = (await navigator.mediaDevices.enumerateDevices()).filter((d) => d.kind === "videoinput");
    const chosen = ui.cameraSelect.value;
    ui.cameraSelect.replaceChildren(new Option("default camera", ""),
      ...devices.map((d, i) => new Option(d.label || `camera ${i + 1}`, d.deviceId)));
    ui.cameraSelect.value = chosen;
  }

  function frameSize() {
    const w = ui.video.videoWidth, h = ui.video.videoHeight;
    const scale = Math.min(1, MAX_SIDE / Math.max(w, h));
    return [Math.round(w * scale), Math.round(h * scale)];
  }

  function nextFrame() { // wait for a new video frame where the browser can say when one is shown
    if (!run || run.inflight || run.stopping) return;
    if (ui.video.requestVideoFrameCallback) ui.video.requestVideoFrameCallback(capture);
    else requestAnimationFrame(capture);
  }

  function capture() {
    if (!run || run.inflight || run.stopping || run.ws.readyState !== WebSocket.OPEN) return;
    if (ui.video.readyState < 2 || !ui.video.videoWidth) { setTimeout(nextFrame, 50); return; }
    const [w, h] = frameSize();
    if (grab.width !== w || grab.height !== h) { grab.width = w; grab.height = h; }
    grab.getContext("2d").drawImage(ui.video, 0, 0, w, h);
    const inflight = { frame: state.sent, width: w, height: h, t0: performance.now() };
    run.inflight = inflight; // set before the asynchronous encode: never two frames in flight
    grab.toBlob((blob) => {
      if (!run || run.inflight !== inflight || run.ws.readyState !== WebSocket.OPEN) return;
      if (!blob) { run.inflight = null; nextFrame(); return; }
      run.ws.send(blob);
      state.sent += 1;
    }, "image/jpeg", 0.85);
  }

  // ---- results ------------------------------------------------------------------------------------------
  function frameDone(frame) {
    const inflight = run && run.inflight;
    if (!inflight || inflight.frame !== frame) return null;
    run.inflight = null;
    state.roundTripMs = performance.now() - inflight.t0;
    const now = performance.now();
    run.doneTimes = run.doneTimes.filter((t) => now - t < 2000).concat(now);
    state.fps = run.doneTimes.length > 1 ? (run.doneTimes.length - 1) / ((now - run.doneTimes[0]) / 1000) : 0;
    return inflight;
  }

  function keep(frame, results, drawn) {
    state.frames[frame] = results;
    delete state.frames[frame - KEPT_FRAMES];
    state.drawnFrames.push(drawn);
    if (state.drawnFrames.length > KEPT_FRAMES) state.drawnFrames.shift();
  }

  function draw(message, size) { // boxes in frame pixels, drawn at the overlay's own resolution
    const canvas = ui.overlay, ratio = window.devicePixelRatio || 1;
    const width = Math.round(canvas.clientWidth * ratio) || size.width;
    const height = Math.round(canvas.clientHeight * ratio) || size.height;
    if (canvas.width !== width || canvas.height !== height) { canvas.width = width; canvas.height = height; }
    const kx = width / size.width, ky = height / size.height;
    const ctx = canvas.getContext("2d");
    ctx.clearRect(0, 0, width, height);
    const fontPx = Math.round(13 * ratio);
    ctx.font = `${fontPx}px system-ui, sans-serif`;
    ctx.textBaseline = "top";
    ctx.lineWidth = 2 * ratio;
    const boxes = [];
    for (const [queryId, tracks] of Object.entries(message.results)) {
      const colour = colourOf(queryId);
      for (const t of tracks) {
        const [x0, y0, x1, y1] = [t.box_xyxy[0] * kx, t.box_xyxy[1] * ky, t.box_xyxy[2] * kx, t.box_xyxy[3] * ky];
        ctx.strokeStyle = colour;
        ctx.strokeRect(x0, y0, x1 - x0, y1 - y0);
        const label = `#${t.track_id} ${t.refer_score.toFixed(2)}`;
        const tw = ctx.measureText(label).width + 6, th = fontPx + 4;
        const ty = y0 >= th ? y0 - th : Math.min(y1, height - th);
        ctx.fillStyle = colour;
        ctx.fillRect(x0, ty, tw, th);
        ctx.fillStyle = "#000000"; // dark text on the light palette: contrast above 4.5:1
        ctx.fillText(label, x0 + 3, ty + 2);
        boxes.push({ query_id: queryId, track_id: t.track_id, box_xyxy: t.box_xyxy, refer_score: t.refer_score, colour });
      }
    }
    return { frame: message.frame, width: size.width, height: size.height, scale: [kx, ky], boxes };
  }

  function showStatus() {
    const durations = state.queries.filter((q) => q.durationS != null).map((q) => `${q.durationS.toFixed(2)} s`);
    const latency = state.roundTripMs == null ? "–" : `${Math.round(state.roundTripMs)} ms`;
    const server = state.latencyMs == null ? "" : ` (server ${Math.round(state.latencyMs)} ms)`;
    ui.status.textContent = `query ${durations.join(", ") || "–"} · latency ${latency}${server} · ` +
      `${state.fps.toFixed(1)} FPS · frames ${state.processed} of ${state.sent} sent · dropped ${state.dropped} · ` +
      `server errors ${state.errors.length}`;
  }

  function onQueryAnswer(message) {
    const query = run.pending.shift();
    if (!query) return;
    if (message.type === "query_added") {
      Object.assign(query, { status: "added", queryId: message.query_id, durationS: message.duration_s });
      say(`Query ${query.n} is tracked${message.duration_s != null ? ` (${message.duration_s.toFixed(2)} s)` : ""}.`);
    } else {
      Object.assign(query, { status: "failed", error: message.message });
      fail(`Query ${query.n}: ${message.message}`);
    }
    renderQueries();
  }

  function onMessage(event) {
    const message = JSON.parse(event.data);
    if (message.dropped && message.dropped.length) state.dropped += message.dropped.length;
    if (message.type === "ready") {
      state.connected = true;
      state.queries.forEach(sendQuery);
      renderQueries();
      say("Tracking.");
      if (!run.media) { ui.video.playbackRate = Number(ui.speed.value); ui.video.play().catch((e) => fail(e.message)); }
      nextFrame();
    } else if (message.type === "query_added") {
      state.queryAdded.push(message);
      onQueryAnswer(message);
    } else if (message.type === "tracks") {
      const size = frameDone(message.frame) || { width: ui.overlay.width, height: ui.overlay.height };
      state.processed += 1;
      state.latencyMs = message.latency_ms;
      keep(message.frame, message.results, (state.drawn = draw(message, size)));
      nextFrame();
    } else if (message.type === "error") {
      state.errors.push(message);
      if (message.frame != null) { frameDone(message.frame); nextFrame(); }
      else if (run.pending.length && message.code !== "idle_timeout") onQueryAnswer(message);
      else fail(message.message);
    } else if (message.type === "end") {
      state.end = message;
    }
    showStatus();
  }

  // ---- start and stop -----------------------------------------------------------------------------------
  async function start() {
    fail("");
    if (apiKey && !TOKEN.test(apiKey)) { fail("This API key has characters a WebSocket cannot carry."); return; }
    let media;
    try {
      media = await openSource();
    } catch (err) {
      fail(err.message || String(err));
      return;
    }
    ui.stage.style.aspectRatio = `${ui.video.videoWidth || 16} / ${ui.video.videoHeight || 9}`;
    const url = new URL("v1/stream", document.baseURI);
    url.protocol = url.protocol === "https:" ? "wss:" : "ws:";
    const ws = new WebSocket(url, apiKey ? ["echotrack", `key.${apiKey}`] : ["echotrack"]); // never in the URL
    run = { ws, media, inflight: null, pending: [], doneTimes: [], stopping: false };
    Object.assign(state, { streaming: true, connected: false, end: null, closed: null });
    ws.onmessage = onMessage;
    ws.onclose = (event) => onClose(ws, event);
    ui.video.onended = () => stop();
    ui.start.disabled = true;
    ui.stop.disabled = false;
    ui.stop.focus();
    renderQueries();
  }

  function stop() {
    if (!run || run.stopping) return;
    run.stopping = true;
    ui.stop.disabled = true;
    const ws = run.ws;
    if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ type: "end" }));
    else ws.close();
    setTimeout(() => { if (ws.readyState !== WebSocket.CLOSED) ws.close(); }, 5000);
  }

  function onClose(ws, event) {
    if (!run || run.ws !== ws) return;
    state.closed = { code: event.code, reason: event.reason };
    if (!state.connected) fail("The server refused the stream (a wrong API key, or no free stream slot).");
    else if (event.code !== 1000 && !run.stopping) fail(`The stream closed (${event.code} ${event.reason}).`);
    if (run.media) run.media.getTracks().forEach((t) => t.stop());
    ui.video.pause();
    run = null;
    Object.assign(state, { streaming: false, connected: false });
    state.queries.forEach((q) => { if (q.status === "added") q.status = "waiting"; });
    ui.start.disabled = false;
    ui.stop.disabled = true;
    ui.start.focus();
    renderQueries();
    say(state.end ? `Stopped: ${state.end.processed} of ${state.end.frames} frames tracked.` : "Stopped.");
    showStatus();
  }

  // ---- wiring -------------------------------------------------------------------------------------------
  function chooseSource() {
    ui.cameraRow.hidden = !ui.sourceCamera.checked;
    ui.fileRow.hidden = ui.sourceCamera.checked;
  }

  async function guarded(action) {
    try { await action(); } catch (err) { fail(err.message || String(err)); }
  }

  ui.keyForm.addEventListener("submit", (event) => {
    event.preventDefault();
    apiKey = ui.apiKey.value.trim();
    guarded(loadModel);
  });
  ui.sourceCamera.addEventListener("change", chooseSource);
  ui.sourceFile.addEventListener("change", chooseSource);
  ui.speed.addEventListener("change", () => { ui.video.playbackRate = Number(ui.speed.value); });
  ui.record.addEventListener("click", () => guarded(recorder ? stopRecording : startRecording));
  ui.audioFile.addEventListener("change", () => {
    const file = ui.audioFile.files[0];
    ui.audioFile.value = "";
    if (file) guarded(() => addAudioFile(file));
  });
  ui.textForm.addEventListener("submit", (event) => {
    event.preventDefault();
    const sentence = ui.queryText.value.trim();
    if (!sentence) { fail("Type the sentence first."); return; }
    ui.queryText.value = "";
    addQuery(`“${sentence}”`, { text: sentence });
  });
  ui.start.addEventListener("click", () => guarded(start));
  ui.stop.addEventListener("click", stop);
  if (!navigator.mediaDevices) {
    ui.record.disabled = true;
    say("Camera and microphone need https:// or http://localhost; video and audio files work here.");
  }
  chooseSource();
  showStatus();
  guarded(loadModel);
})();
