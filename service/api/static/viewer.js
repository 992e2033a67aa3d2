// dfvo's live viewer: one session's event stream (/sessions/{id}/events) drawn on two canvases.
// Plain JavaScript, no dependencies. What it drew is readable from the page (window.dfvoViewer), so a
// browser test can check the drawing against the served poses.
(() => {
  "use strict";
  const sid = document.body.dataset.session;
  const token = new URLSearchParams(location.search).get("access_token");
  const query = token ? `?access_token=${encodeURIComponent(token)}` : "";

  const METHOD_COLOURS = {
    initial: "#8a94a3", essential: "#2f6fde", pnp: "#e8820c", essential_rotation: "#8b47d6",
    rotation_only: "#1c9c5a", no_motion: "#b0b7c2", constant_motion: "#d92d2d", rotation_depth: "#c2489a",
  };
  const STATE_COLOURS = { initialising: "#b0b7c2", tracking: "#2fa35a", lost: "#d92d2d" };
  const SOURCE_COLOURS = {
    depth: "#2f6fde", pnp: "#e8820c", ground_truth: "#1c9c5a", relative: "#8b47d6",
    previous: "#b0b7c2", unknown: "#d92d2d", none: "#d0d4da",
  };

  const frames = []; // the pose events since the stream (re)started or the session was reset
  const view = {
    frames, resets: 0, status: "connecting", drawnVertices: [], drawnRefinedVertices: [], groundTruth: null,
    // the newest frame's image as drawn: its index, the correspondences served and those drawn
    image: null,
    // world (x, z) of every vertex of the drawn path, in frame order
    vertices: () => frames.map((f) => [f.position[0], f.position[2]]),
    // with the local map: (x, z) of every frame after the later adjustments (empty without revisions)
    refinedVertices: () => refined().map((p) => [p[0], p[2]]),
    // the ground truth's (x, z), moved so that it starts where the estimate does (at its first frame)
    truthVertices: () => alignedTruth().map((p) => [p[0], p[2]]),
  };

  // 4x4 from 12 row-major numbers, and the few matrix operations the alignment needs
  const mat = (v) => [[v[0], v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]], [v[8], v[9], v[10], v[11]], [0, 0, 0, 1]];
  const mul = (a, b) => a.map((row) => b[0].map((_, j) => row.reduce((s, x, k) => s + x * b[k][j], 0)));
  const inv = (T) => {
    const R = [0, 1, 2].map((i) => [0, 1, 2].map((j) => T[j][i]));
    const t = [0, 1, 2].map((i) => -(R[i][0] * T[0][3] + R[i][1] * T[1][3] + R[i][2] * T[2][3]));
    return [[...R[0], t[0]], [...R[1], t[1]], [...R[2], t[2]], [0, 0, 0, 1]];
  };

  // the ground-truth entry of the estimate's first frame: by timestamp where both have one (TUM), else by index
  function truthIndex(f, gt) {
    if (f.timestamp !== null && gt.timestamp.every((t) => t !== null)) {
      let best = 0;
      gt.timestamp.forEach((t, i) => { if (Math.abs(t - f.timestamp) < Math.abs(gt.timestamp[best] - f.timestamp)) best = i; });
      return best;
    }
    const i = gt.frame_index.indexOf(f.frame_index);
    return i < 0 ? null : i;
  }

  function alignedTruth() {
    const gt = view.groundTruth;
    if (!gt || !frames.length || !frames[0].T_w_c) return [];
    const i = truthIndex(frames[0], gt);
    if (i === null) return [];
    const align = mul(frames[0].T_w_c, inv(mat(gt.T_w_c_3x4[i])));
    return gt.T_w_c_3x4.map((v) => { const T = mul(align, mat(v)); return [T[0][3], T[1][3], T[2][3]]; });
  }
  window.dfvoViewer = view;

  // The local map's adjusted trajectory (as GET trajectory?kind=refined): a keyframe takes its newest
  // revision; any other frame moves with the keyframe before it (T_kf' · T_kf⁻¹ · T_f).
  function refined() {
    if (!frames.some((f) => f.revisions && f.revisions.length)) return [];
    const latest = new Map(), online = new Map();
    let anchor = null;
    const anchors = frames.map((f) => {
      const T = mat(f.T_w_c.slice(0, 3).flat());
      online.set(f.frame_index, T);
      if (f.keyframe) { anchor = f.frame_index; latest.set(anchor, T); }
      for (const r of f.revisions || []) latest.set(r.frame_index, mat(r.T_w_c.slice(0, 3).flat()));
      return anchor;
    });
    return frames.map((f, i) => {
      const kf = anchors[i];
      let T = online.get(f.frame_index);
      if (latest.has(f.frame_index)) T = latest.get(f.frame_index);
      else if (kf !== null && latest.has(kf)) T = mul(mul(latest.get(kf), inv(online.get(kf))), T);
      return [T[0][3], T[1][3], T[2][3]];
    });
  }

  const pathCanvas = document.getElementById("path");
  const timeCanvas = document.getElementById("timeline");
  const badge = document.getElementById("state");
  const count = document.getElementById("count");
  const newest = document.getElementById("newest");

  function setStatus(text, kind) {
    view.status = text;
    badge.textContent = text;
    badge.className = `badge ${kind || text}`;
  }

  let pending = false;
  function schedule() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => { pending = false; draw(); });
  }

  function draw() {
    drawPath();
    drawTimeline();
    drawNewest();
    count.textContent = `${frames.length} frame${frames.length === 1 ? "" : "s"}`;
  }

  // Top view: x to the right, z (the first camera's forward) up; equal scale on both axes.
  function drawPath() {
    const ctx = pathCanvas.getContext("2d");
    const w = pathCanvas.width, h = pathCanvas.height, pad = 36;
    ctx.clearRect(0, 0, w, h);
    const pts = view.vertices();
    const truth = view.truthVertices();
    const adjusted = view.refinedVertices();
    let xmin = pts.length ? Infinity : -1, xmax = pts.length ? -Infinity : 1;
    let zmin = xmin, zmax = xmax;
    for (const [x, z] of [...pts, ...truth, ...adjusted]) {
      xmin = Math.min(xmin, x); xmax = Math.max(xmax, x); zmin = Math.min(zmin, z); zmax = Math.max(zmax, z);
    }
    const span = Math.max(xmax - xmin, zmax - zmin, 0.05);
    const s = Math.min(w - 2 * pad, h - 2 * pad) / span;
    const cx = (xmin + xmax) / 2, cz = (zmin + zmax) / 2;
    const toCanvas = (p) => [w / 2 + (p[0] - cx) * s, h / 2 - (p[1] - cz) * s];
    drawGrid(ctx, w, h, s, cx, cz);
    if (truth.length) {
      ctx.lineWidth = 2; ctx.strokeStyle = "#b0b7c2"; ctx.setLineDash([5, 4]);
      ctx.beginPath();
      truth.map(toCanvas).forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
      ctx.stroke(); ctx.setLineDash([]);
    }
    if (adjusted.length) { // the local map's adjusted trajectory under the online one
      ctx.lineWidth = 3; ctx.strokeStyle = "rgba(28, 156, 90, 0.55)";
      ctx.beginPath();
      adjusted.map(toCanvas).forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
      ctx.stroke();
    }
    view.drawnRefinedVertices = adjusted.map(toCanvas);
    const drawn = pts.map(toCanvas);
    ctx.lineWidth = 2;
    ctx.lineCap = "round"; ctx.lineJoin = "round"; // ink at every vertex, the newest (the line's end) included
    ctx.strokeStyle = "#2f6fde";
    ctx.beginPath();
    drawn.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
    ctx.stroke();
    frames.forEach((f, i) => {
      if (f.tracking_state === "tracking" && f.method === "essential") return;
      const [x, y] = drawn[i];
      ctx.fillStyle = f.tracking_state === "lost" ? STATE_COLOURS.lost : (METHOD_COLOURS[f.method] || "#000");
      ctx.beginPath(); ctx.arc(x, y, 3, 0, 2 * Math.PI); ctx.fill();
    });
    if (drawn.length) {
      const [x, y] = drawn[drawn.length - 1];
      ctx.strokeStyle = "#1d2430"; ctx.lineWidth = 2;
      ctx.beginPath(); ctx.arc(x, y, 6, 0, 2 * Math.PI); ctx.stroke();
    }
    view.drawnVertices = drawn;
  }

  function drawGrid(ctx, w, h, s, cx, cz) {
    const raw = 80 / s;
    const step = [0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500].find((v) => v >= raw) || 1000;
    ctx.strokeStyle = "#eef1f4"; ctx.fillStyle = "#8a94a3"; ctx.lineWidth = 1; ctx.font = "11px system-ui";
    const x0 = cx - w / 2 / s, x1 = cx + w / 2 / s, z0 = cz - h / 2 / s, z1 = cz + h / 2 / s;
    for (let x = Math.ceil(x0 / step) * step; x <= x1; x += step) {
      const px = w / 2 + (x - cx) * s;
      ctx.beginPath(); ctx.moveTo(px, 0); ctx.lineTo(px, h); ctx.stroke();
      ctx.fillText(`${+x.toFixed(3)}`, px + 2, h - 4);
    }
    for (let z = Math.ceil(z0 / step) * step; z <= z1; z += step) {
      const py = h / 2 - (z - cz) * s;
      ctx.beginPath(); ctx.moveTo(0, py); ctx.lineTo(w, py); ctx.stroke();
      ctx.fillText(`${+z.toFixed(3)}`, 2, py - 2);
    }
  }

  // One row per quantity, frame index along x.
  function drawTimeline() {
    const ctx = timeCanvas.getContext("2d");
    const w = timeCanvas.width, h = timeCanvas.height, left = 120, right = 10;
    ctx.clearRect(0, 0, w, h);
    ctx.font = "12px system-ui";
    const n = frames.length;
    const first = n ? frames[0].frame_index : 0, last = n ? frames[n - 1].frame_index : 1;
    const bar = (w - left - right) / Math.max(last - first + 1, 1); // one slot per frame index
    const fx = (i) => left + (i - first) * bar;
    const rows = [["state", 24], ["method", 24], ["step (m)", 80], ["inliers", 80], ["latency (ms)", 80]];
    let y = 6;
    const top = {};
    rows.forEach(([name, height]) => {
      top[name] = [y, height];
      ctx.fillStyle = "#6b7686"; ctx.textAlign = "left"; ctx.fillText(name, 4, y + Math.min(height, 24) / 2 + 4);
      ctx.strokeStyle = "#eef1f4"; ctx.strokeRect(left, y, w - left - right, height);
      y += height + 10;
    });
    frames.forEach((f) => {
      const x = fx(f.frame_index);
      let [ry, rh] = top.state;
      const wide = Math.max(bar - (bar > 4 ? 1 : 0), 1);
      ctx.fillStyle = STATE_COLOURS[f.tracking_state] || "#000"; ctx.fillRect(x, ry, wide, rh);
      [ry, rh] = top.method;
      ctx.fillStyle = METHOD_COLOURS[f.method] || "#000"; ctx.fillRect(x, ry, wide, rh);
    });
    // the length of each frame's own step: what its scale gave it, coloured by the scale's source
    const steps = frames.map((f, i) => {
      if (i === 0) return null;
      const p = frames[i - 1].position, q = f.position;
      return Math.hypot(q[0] - p[0], q[1] - p[1], q[2] - p[2]);
    });
    plot(ctx, top["step (m)"], fx, bar, [[(f, i) => steps[i], (f) => SOURCE_COLOURS[f.scale_source] || "#000"]]);
    plot(ctx, top.inliers, fx, bar, [
      [(f) => f.inliers.essential_inliers || null, () => METHOD_COLOURS.essential],
      [(f) => f.inliers.pnp_inliers || null, () => METHOD_COLOURS.pnp],
    ]);
    plot(ctx, top["latency (ms)"], fx, bar, [[(f) => f.pipeline_ms, () => "#1d2430"]]);
  }

  // dots of one or more series in a row, on one scale from 0 to the largest value
  function plot(ctx, [y, h], fx, bar, series) {
    const ok = (v) => v !== null && v !== undefined && Number.isFinite(v);
    const vals = series.map(([value]) => frames.map(value));
    let max = 0;
    for (const vs of vals) for (const v of vs) if (ok(v)) max = Math.max(max, v);
    if (max <= 0) return;
    max *= 1.1;
    ctx.fillStyle = "#8a94a3"; ctx.textAlign = "right";
    ctx.fillText(`${+max.toPrecision(3)}`, 114, y + 10); ctx.fillText("0", 114, y + h);
    ctx.textAlign = "left";
    const dx = Math.max(bar / 2 - 2, 0);
    series.forEach(([, colour], k) => {
      frames.forEach((f, i) => {
        const v = vals[k][i];
        if (!ok(v)) return;
        ctx.fillStyle = colour(f);
        ctx.fillRect(fx(f.frame_index) + dx, y + h - (v / max) * h - 2, 4, 4);
      });
    });
  }

  function drawNewest() {
    const f = frames[frames.length - 1];
    if (!f) { newest.innerHTML = "<dt>waiting</dt><dd>for the first pose</dd>"; return; }
    const fmt = (v, d = 3) => (v === null || v === undefined ? "–" : Number(v).toFixed(d));
    const entries = [
      ["frame", `${f.frame_index}${f.timestamp === null ? "" : ` (t = ${fmt(f.timestamp)} s)`}`],
      ["state", f.tracking_state], ["method", f.method],
      ["position (m)", f.position.map((v) => fmt(v)).join(", ")],
      ["scale", `${fmt(f.scale, 4)} from ${f.scale_source}${f.metric ? " (metric)" : ""}`
        + (f.scale_network === null || f.scale_network === undefined ? ""
          : `; the network ${fmt(f.scale_network, 4)}, carried ${fmt(f.scale_relative, 4)}`)],
      ["metres?", f.metric_verdict
        ? `${f.metric_verdict} (confidence ${fmt(f.scale_confidence, 2)}; ground ${f.ground_height_m === null || f.ground_height_m === undefined ? "not seen" : `${fmt(f.ground_height_m, 2)} m below`})`
        : "–"],
      ["inliers", `E ${f.inliers.essential_inliers ?? "–"}, PnP ${f.inliers.pnp_inliers ?? "–"} of ${f.inliers.correspondences ?? "–"}`],
      ["latency", `${fmt(f.pipeline_ms, 1)} ms`], ["why", f.reason || "–"],
    ];
    newest.replaceChildren(...entries.flatMap(([k, v]) => {
      const dt = document.createElement("dt"); dt.textContent = k;
      const dd = document.createElement("dd"); dd.textContent = v;
      return [dt, dd];
    }));
  }

  // The newest frame (its working image) with its selected correspondences: a line from where each point
  // was in the previous frame to where it is now, a dot at the latter.
  const imageCanvas = document.getElementById("image");
  const imageCaption = document.getElementById("image-caption");
  let imageLoads = 0; // an image that finishes loading after a newer one was asked for is not drawn
  function clearImage() {
    imageLoads += 1;
    imageCanvas.getContext("2d").clearRect(0, 0, imageCanvas.width, imageCanvas.height);
    view.image = null;
    imageCaption.textContent = "its image appears while this page is open";
  }
  function drawImage(f) {
    const img = new Image();
    const load = ++imageLoads;
    img.onload = () => {
      if (load !== imageLoads) return;
      imageCanvas.width = f.width; imageCanvas.height = f.height;
      const ctx = imageCanvas.getContext("2d");
      ctx.drawImage(img, 0, 0, f.width, f.height);
      ctx.lineWidth = 1; ctx.strokeStyle = "rgba(255, 214, 0, 0.9)"; ctx.fillStyle = "#2fe37a";
      let drawn = 0;
      for (const [xr, yr, xc, yc] of f.matches) {
        ctx.beginPath(); ctx.moveTo(xr, yr); ctx.lineTo(xc, yc); ctx.stroke();
        ctx.fillRect(xc - 1.5, yc - 1.5, 3, 3);
        drawn += 1;
      }
      view.image = { frame_index: f.frame_index, width: f.width, height: f.height, matches: f.matches.length, drawnMatches: drawn };
      imageCaption.textContent = `frame ${f.frame_index}: ${f.matches.length} of its selected correspondences (previous → now)`;
    };
    img.src = f.image;
  }

  document.getElementById("legend").innerHTML = Object.entries(METHOD_COLOURS)
    .map(([m, c]) => `<span><i style="background:${c}"></i>${m}</span>`).join("");

  const events = new EventSource(`/sessions/${encodeURIComponent(sid)}/events${query}`);
  events.addEventListener("session", () => {
    frames.length = 0; // a (re)connected stream sends the trajectory so far again
    setStatus("connected", "initialising");
    schedule();
  });
  events.addEventListener("ground_truth", (e) => {
    view.groundTruth = JSON.parse(e.data);
    document.getElementById("legend").insertAdjacentHTML("beforeend",
      `<span><i style="background:#b0b7c2"></i>ground truth (${view.groundTruth.frame_index.length} poses, aligned at the first frame)</span>`);
    schedule();
  });
  let mapShown = false;
  events.addEventListener("pose", (e) => {
    const f = JSON.parse(e.data);
    frames.push(f);
    if (!mapShown && f.revisions && f.revisions.length) {
      mapShown = true;
      document.getElementById("legend").insertAdjacentHTML("beforeend",
        '<span><i style="background:rgba(28, 156, 90, 0.55)"></i>adjusted by the local map</span>');
    }
    setStatus(f.tracking_state);
    schedule();
  });
  events.addEventListener("frame", (e) => drawImage(JSON.parse(e.data)));
  events.addEventListener("reset", () => {
    frames.length = 0;
    clearImage();
    view.resets += 1;
    setStatus("reset");
    schedule();
  });
  events.addEventListener("store_unavailable", () => setStatus("store unavailable", "lost"));
  events.addEventListener("gone", () => { events.close(); setStatus("gone"); });
  events.onerror = () => { if (view.status !== "gone") setStatus("reconnecting", "lost"); };
  draw();
})();
