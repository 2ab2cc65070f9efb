// panoloc web page: upload a photo, POST it to /v1/localize, draw the ranked panoramas.
// Plain browser JavaScript, no build step and nothing fetched from elsewhere. Every URL is
// relative, so the page also works behind a path prefix.
"use strict";

(function () {
  const SVG_NS = "http://www.w3.org/2000/svg";
  const THUMB_WIDTH = 512;

  // Renders have a small pool of their own, so a page's ten images may find it full (503 with
  // Retry-After): a failed image is asked for again, up to three times, after 1, 2 and 3 s.
  function loadImage(img, url, onFail, tries = 3) {
    let left = tries;
    img.addEventListener("error", () => {
      if (left > 0) {
        left -= 1;
        setTimeout(() => {
          img.src = url;
        }, 1000 * (tries - left));
      } else {
        onFail();
      }
    });
    img.src = url;
  }
  const $ = (sel, root) => (root || document).querySelector(sel);

  const form = $("#query");
  const fileInput = $("#file");
  const drop = $("#drop");
  const preview = $("#preview");
  const fileName = $("#file-name");
  const submit = $("#submit");
  const statusLine = $("#status");
  const errorBox = $("#error");
  const answer = $("#answer");
  const resultsList = $("#results");
  const summary = $("#summary");
  const map = $("#map");
  const template = $("#result-template");

  let photo = null; // the File to send
  let photoUrl = null; // its object URL, shown as the preview and beside each window
  const metaCache = new Map(); // panorama id -> Promise of its metadata

  function setState(state) {
    document.body.dataset.state = state;
  }
  setState("idle");

  // ---- choosing a photo -------------------------------------------------------------------

  function choose(file) {
    hideError();
    if (!file) return;
    if (file.type && !file.type.startsWith("image/")) {
      showError(`${file.name} is not an image (${file.type}).`);
      return;
    }
    photo = file;
    if (photoUrl) URL.revokeObjectURL(photoUrl);
    photoUrl = URL.createObjectURL(file);
    preview.src = photoUrl;
    preview.hidden = false;
    drop.classList.add("has-photo");
    fileName.textContent = `${file.name} (${formatBytes(file.size)})`;
  }

  preview.addEventListener("error", () => {
    preview.hidden = true;
    fileName.textContent += " (this browser cannot preview it)";
  });

  fileInput.addEventListener("change", () => choose(fileInput.files[0]));

  ["dragenter", "dragover"].forEach((type) =>
    drop.addEventListener(type, (e) => {
      e.preventDefault();
      drop.classList.add("dragging");
    }),
  );
  ["dragleave", "dragend"].forEach((type) => drop.addEventListener(type, () => drop.classList.remove("dragging")));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("dragging");
    const files = e.dataTransfer && e.dataTransfer.files;
    if (!files || files.length === 0) return;
    try {
      fileInput.files = files; // keeps the input and the dropped file in step where allowed
    } catch (_) {
      /* older browsers: the File alone is enough */
    }
    choose(files[0]);
  });
  // A photo dropped beside the drop zone must not navigate away from the page.
  window.addEventListener("dragover", (e) => e.preventDefault());
  window.addEventListener("drop", (e) => e.preventDefault());

  // ---- asking the server ------------------------------------------------------------------

  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    hideError();
    if (!photo) {
      showError("Choose or drop a photo first.");
      return;
    }
    const body = new FormData();
    body.append("image", photo, photo.name || "photo.jpg");
    for (const name of ["top_n", "lat", "lon", "radius_m"]) {
      const value = $("#" + name).value.trim();
      if (value !== "") body.append(name, value);
    }
    const lat = $("#lat").value.trim();
    const lon = $("#lon").value.trim();
    if ((lat === "") !== (lon === "")) {
      showError("Give both latitude and longitude for a GPS prior, or neither.");
      return;
    }

    submit.disabled = true;
    setState("loading");
    statusLine.textContent = "Localizing…";
    const started = performance.now();
    try {
      const response = await fetch("v1/localize", { method: "POST", body });
      const data = await readJson(response);
      if (!response.ok) throw apiError(response, data);
      if (!data || !Array.isArray(data.results)) throw new Error("The server's answer has no results list.");
      render(data, lat !== "" ? { lat: +lat, lon: +lon, radius_m: +$("#radius_m").value || null } : null);
      const ms = Math.round(performance.now() - started);
      statusLine.textContent = `${data.results.length} match${data.results.length === 1 ? "" : "es"} in ${ms} ms.`;
      setState("done");
    } catch (err) {
      statusLine.textContent = "";
      showError(err.message || String(err));
      setState("error");
    } finally {
      submit.disabled = false;
    }
  });

  async function readJson(response) {
    const text = await response.text();
    if (text === "") return null;
    try {
      return JSON.parse(text);
    } catch (_) {
      if (response.ok) throw new Error("The server's answer is not JSON.");
      return { rawText: text };
    }
  }

  function apiError(response, data) {
    const err = data && data.error;
    if (err && err.message) {
      return new Error(`${err.message}${err.code ? ` (${err.code}, HTTP ${response.status})` : ""}`);
    }
    const detail = data && data.rawText ? `: ${data.rawText.slice(0, 200)}` : "";
    return new Error(`HTTP ${response.status} ${response.statusText}${detail}`);
  }

  function showError(message) {
    errorBox.textContent = message;
    errorBox.hidden = false;
  }

  function hideError() {
    errorBox.textContent = "";
    errorBox.hidden = true;
  }

  // ---- results -----------------------------------------------------------------------------

  function render(data, prior) {
    resultsList.replaceChildren();
    answer.hidden = false;
    const t = data.timing_ms || {};
    const parts = [];
    if (data.encoder) parts.push(`encoder ${data.encoder}`);
    if (t.total != null) {
      parts.push(
        `server ${fixed(t.total, 1)} ms (decode ${fixed(t.decode, 1)}, encode ${fixed(t.encode, 1)}, ` +
          `search ${fixed(t.search, 1)})`,
      );
    }
    summary.textContent = data.results.length === 0 ? "No panorama matched." : parts.join(" · ");
    data.results.forEach((r) => resultsList.appendChild(renderResult(r)));
    drawMap(data.results, prior);
  }

  function renderResult(r) {
    const li = template.content.firstElementChild.cloneNode(true);
    const w = r.window || {};
    li.id = `result-${r.rank}`;
    li.dataset.rank = r.rank;
    li.dataset.panoramaId = r.panorama_id;
    if (r.external_id != null) li.dataset.externalId = r.external_id;

    const title = r.external_id != null ? r.external_id : `Panorama ${r.panorama_id}`;
    $(".rank-badge", li).textContent = r.rank;
    $(".result-title", li).textContent = `#${r.rank} ${title}`;
    $(".position", li).textContent =
      r.lat != null && r.lon != null ? `${fixed(r.lat, 6)}, ${fixed(r.lon, 6)}` : "position unknown";

    // The panorama thumbnail; the overlay's user space is the stored panorama's pixels.
    const id = encodeURIComponent(r.panorama_id);
    const thumb = $(".thumb", li);
    thumb.alt = `Panorama ${title}, with the matching window outlined`;
    const caption = $(".pano-caption", li);
    caption.textContent = `Window ${w.index} of the panorama, centred at yaw ${fixed(wrapDeg(w.yaw_deg), 1)}°`;
    panoramaMeta(r.panorama_id)
      .then((meta) => drawWindow($(".overlay", li), meta, r, li))
      .catch((err) => {
        li.dataset.overlay = "failed";
        caption.textContent += ` (the window outline needs the panorama's size: ${err.message})`;
      });

    loadImage(thumb, `v1/panoramas/${id}/image?max_width=${THUMB_WIDTH}`, () => {
      thumb.dataset.failed = "true";
      caption.textContent += " (the panorama image could not be loaded)";
    });

    $(".query-view", li).src = photoUrl;
    const view = $(".window-view", li);
    view.alt = `Window ${w.index} of ${title}, rendered as a photo`;
    loadImage(view, `v1/panoramas/${id}/image?window=${encodeURIComponent(w.index)}`, () => {
      view.dataset.failed = "true";
      $(".window-caption", li).textContent += " (could not be loaded)";
    });
    $(".window-caption", li).textContent = `Window ${w.index}` + (w.fov_deg != null ? ` (${fixed(w.fov_deg, 0)}° wide${w.pitch_deg ? `, tilted ${fixed(w.pitch_deg, 0)}°` : ""})` : "");

    $(".score", li).textContent = fixed(r.score, 3);
    const conf = $(".confidence", li);
    if (r.confidence != null) {
      conf.textContent = `${Math.round(r.confidence * 100)}%`;
    } else {
      conf.textContent = "n/a";
      conf.title = "No calibration fits this gallery's encoder and windows";
    }
    const yaw = r.yaw_deg != null ? r.yaw_deg : w.yaw_deg;
    $(".yaw", li).textContent = yaw != null ? `${fixed(wrapDeg(yaw), 1)}°` : "—";

    const heading = $(".heading", li);
    const arrow = $(".heading-arrow", li);
    if (w.heading_deg == null) {
      heading.classList.add("heading-unknown");
      arrow.style.display = "none";
      $(".heading-text", heading).textContent = "unknown";
    } else {
      const h = ((w.heading_deg % 360) + 360) % 360;
      $(".needle", arrow).setAttribute("transform", `rotate(${h.toFixed(1)})`);
      $("title", arrow).textContent = `Heading ${h.toFixed(0)}° ${compassPoint(h)}`;
      $(".heading-text", heading).textContent = `${h.toFixed(0)}° ${compassPoint(h)}`;
      heading.dataset.headingDeg = h.toFixed(1);
    }
    return li;
  }

  function panoramaMeta(id) {
    if (!metaCache.has(id)) {
      const p = fetch(`v1/panoramas/${encodeURIComponent(id)}`).then(async (response) => {
        const data = await readJson(response);
        if (!response.ok) throw apiError(response, data);
        if (!data || !(data.width > 0) || !(data.height > 0)) throw new Error("no width and height");
        return data;
      });
      p.catch(() => metaCache.delete(id)); // let a later answer try again
      metaCache.set(id, p);
    }
    return metaCache.get(id);
  }

  // The window's box, in one piece or cut in two where it runs over the right edge (the seam).
  function seamParts(bbox, width) {
    const x = ((bbox.x % width) + width) % width;
    const w = Math.min(bbox.width, width);
    if (x + w <= width) return [{ x, width: w }];
    return [
      { x, width: width - x },
      { x: 0, width: x + w - width },
    ];
  }

  function drawWindow(svg, meta, r, li) {
    const W = meta.width;
    const H = meta.height;
    svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
    svg.replaceChildren();
    const b = r.window && r.window.bbox;
    if (!b) return;
    const parts = seamParts(b, W);
    parts.forEach((part, i) => {
      const rect = svgEl("rect", {
        class: "window-box" + (parts.length > 1 ? (i === 0 ? " seam-right" : " seam-left") : ""),
        x: part.x,
        y: b.y,
        width: part.width,
        height: b.height,
        "vector-effect": "non-scaling-stroke",
      });
      svg.appendChild(rect);
    });
    const yaw = r.yaw_deg != null ? r.yaw_deg : r.window.yaw_deg;
    if (yaw != null) {
      const x = ((((yaw % 360) + 360) % 360) / 360) * W;
      svg.appendChild(
        svgEl("line", { class: "yaw-line", x1: x, x2: x, y1: b.y, y2: b.y + b.height, "vector-effect": "non-scaling-stroke" }),
      );
    }
    li.dataset.overlay = parts.length === 2 ? "wrapped" : "drawn";
  }

  // ---- the map -----------------------------------------------------------------------------

  const MAP_W = 320;
  const MAP_H = 240;
  const MAP_PAD = 28;
  const M_PER_DEG = 111320;

  function drawMap(results, prior) {
    map.replaceChildren(svgEl("title", { id: "map-title" }, "Map of the matched panoramas"));
    map.appendChild(svgEl("rect", { class: "map-bg", x: 0, y: 0, width: MAP_W, height: MAP_H }));
    const hits = results.filter((r) => r.lat != null && r.lon != null);
    const caption = $("#map-caption");
    const missing = results.length - hits.length;
    if (hits.length === 0) {
      map.appendChild(svgEl("text", { class: "map-empty", x: MAP_W / 2, y: MAP_H / 2, "text-anchor": "middle" }, "No positions to map"));
      caption.textContent = "None of the matches has a position.";
      return;
    }
    const points = hits.map((r) => [r.lat, r.lon]);
    if (prior && isFinite(prior.lat) && isFinite(prior.lon)) points.push([prior.lat, prior.lon]);
    const lat0 = points.reduce((s, p) => s + p[0], 0) / points.length;
    const k = Math.cos((lat0 * Math.PI) / 180);
    const xs = points.map((p) => p[1] * k);
    const ys = points.map((p) => p[0]);
    let [minX, maxX, minY, maxY] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
    // At least ~12 m across, so one hit, or hits a metre apart, do not zoom in without end.
    const minSpan = 12 / M_PER_DEG;
    if (maxX - minX < minSpan) [minX, maxX] = [(minX + maxX) / 2 - minSpan / 2, (minX + maxX) / 2 + minSpan / 2];
    if (maxY - minY < minSpan) [minY, maxY] = [(minY + maxY) / 2 - minSpan / 2, (minY + maxY) / 2 + minSpan / 2];
    const scale = Math.min((MAP_W - 2 * MAP_PAD) / (maxX - minX), (MAP_H - 2 * MAP_PAD) / (maxY - minY));
    const cx = (minX + maxX) / 2;
    const cy = (minY + maxY) / 2;
    const project = (lat, lon) => [MAP_W / 2 + (lon * k - cx) * scale, MAP_H / 2 - (lat - cy) * scale];

    if (prior && isFinite(prior.lat) && isFinite(prior.lon)) {
      const [px, py] = project(prior.lat, prior.lon);
      const g = svgEl("g", { class: "prior" });
      if (prior.radius_m > 0) {
        // An ellipse, so `#map circle` stays one per hit.
        const r = (prior.radius_m / M_PER_DEG) * scale;
        g.appendChild(svgEl("ellipse", { class: "prior-radius", cx: px, cy: py, rx: r, ry: r }));
      }
      g.appendChild(svgEl("path", { class: "prior-mark", d: `M${px - 6},${py} h12 M${px},${py - 6} v12` }));
      g.appendChild(svgEl("title", {}, "GPS prior"));
      map.appendChild(g);
    }

    // Lowest rank last, so rank 1 is drawn on top.
    hits
      .slice()
      .sort((a, b) => b.rank - a.rank)
      .forEach((r) => {
        const [x, y] = project(r.lat, r.lon);
        const g = svgEl("g", { class: "hit" + (r.rank === 1 ? " best" : ""), "data-rank": r.rank, tabindex: 0 });
        g.appendChild(svgEl("circle", { cx: x.toFixed(1), cy: y.toFixed(1), r: 9, "data-rank": r.rank }));
        g.appendChild(svgEl("text", { x: x.toFixed(1), y: (y + 3.5).toFixed(1), "text-anchor": "middle" }, String(r.rank)));
        g.appendChild(svgEl("title", {}, `#${r.rank} ${r.external_id != null ? r.external_id : "panorama " + r.panorama_id}`));
        const go = () => {
          const target = document.getElementById(`result-${r.rank}`);
          if (target) target.scrollIntoView({ behavior: "smooth", block: "start" });
        };
        g.addEventListener("click", go);
        g.addEventListener("keydown", (e) => {
          if (e.key === "Enter" || e.key === " ") go();
        });
        map.appendChild(g);
      });

    drawScaleBar(scale);
    map.appendChild(svgEl("text", { class: "map-north", x: MAP_W - 12, y: 16, "text-anchor": "middle" }, "N↑"));
    caption.textContent =
      "Hits by rank (equirectangular, north up)." + (missing > 0 ? ` ${missing} without a position not shown.` : "");
  }

  function drawScaleBar(scale) {
    const pxPerM = scale / M_PER_DEG;
    const target = (MAP_W / 4) / pxPerM;
    const pow = Math.pow(10, Math.floor(Math.log10(target)));
    const metres = [1, 2, 5, 10].map((m) => m * pow).filter((m) => m <= target).pop() || pow;
    const len = metres * pxPerM;
    const x = 10;
    const y = MAP_H - 10;
    const g = svgEl("g", { class: "scale-bar" });
    g.appendChild(svgEl("path", { d: `M${x},${y - 4} v4 h${len.toFixed(1)} v-4` }));
    const label = metres >= 1000 ? `${metres / 1000} km` : `${metres} m`;
    g.appendChild(svgEl("text", { x: x + len / 2, y: y - 6, "text-anchor": "middle" }, label));
    map.appendChild(g);
  }

  // ---- helpers -----------------------------------------------------------------------------

  function svgEl(name, attrs, text) {
    const el = document.createElementNS(SVG_NS, name);
    for (const [k, v] of Object.entries(attrs || {})) el.setAttribute(k, v);
    if (text != null) el.textContent = text;
    return el;
  }

  function wrapDeg(v) {
    return typeof v === "number" ? ((v % 360) + 360) % 360 : v;
  }

  function fixed(v, digits) {
    return typeof v === "number" && isFinite(v) ? v.toFixed(digits) : "—";
  }

  function formatBytes(n) {
    if (n < 1024) return `${n} B`;
    if (n < 1024 * 1024) return `${(n / 1024).toFixed(0)} KB`;
    return `${(n / 1024 / 1024).toFixed(1)} MB`;
  }

  function compassPoint(deg) {
    const names = ["N", "NE", "E", "SE", "S", "SW", "W", "NW"];
    return names[Math.round(deg / 45) % 8];
  }
})();
