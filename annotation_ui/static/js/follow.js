// The follow task: walk someone's directions through the street view with the
// paper's nine actions (eight directions relative to the way you face, and stop).
// The server decides every move: this page only says which action was chosen and
// shows the state it gets back (the view, already turned to the heading; the
// roads; the budget). It never knows the route or where the nodes are.
(function () {
  "use strict";
  var root = document.getElementById("follow");
  if (!root) return;
  var mode = root.dataset.mode;
  var state = JSON.parse(document.getElementById("follow-data").textContent);
  var form = document.getElementById("follow-form");
  var canvas = document.getElementById("pano");
  var chevrons = document.getElementById("chevrons");
  var viewer = new window.T2NViewer(canvas);
  var fovDeg = parseFloat(root.dataset.fov || "90");
  var stepNo = document.getElementById("step-no");
  var clientTs = document.getElementById("client-ts");
  var drags = document.getElementById("view-drags");
  var confirmBox = document.getElementById("stop-confirm");
  var errorEl = document.getElementById("follow-error");
  var busy = false, finished = false;
  var SVG = "http://www.w3.org/2000/svg";
  var NAMES = ["straight on", "forward right", "right", "back right", "turn back", "back left", "left", "forward left"];

  function sectorOf(rel) { return Math.floor((((rel % 360) + 360) % 360 + 22.5) / 45) % 8; }
  function yawDeg() { return viewer.yaw * 180 / Math.PI; }

  // Chevrons on the ground where a road leaves, for the part of the circle in view.
  function drawChevrons() {
    while (chevrons.firstChild) chevrons.removeChild(chevrons.firstChild);
    var W = canvas.width, H = canvas.height, f = (W / 2) / Math.tan(fovDeg * Math.PI / 360);
    (state.roads || []).forEach(function (rel) {
      var d = ((rel - yawDeg()) % 360 + 540) % 360 - 180;  // -180..180 from the view's centre
      if (Math.abs(d) > fovDeg / 2 - 4) return;
      var x = W / 2 + f * Math.tan(d * Math.PI / 180);
      var g = document.createElementNS(SVG, "g");
      g.setAttribute("class", "chevron");
      g.setAttribute("transform", "translate(" + x.toFixed(1) + "," + (H * 0.84).toFixed(1) + ") rotate(" + (d * 0.6).toFixed(1) + ")");
      var p = document.createElementNS(SVG, "path");
      p.setAttribute("d", "M-18,10 L0,-12 L18,10 L0,2 Z");
      g.appendChild(p);
      chevrons.appendChild(g);
    });
  }

  function show() {
    stepNo.value = String(state.step_no);
    var noImg = document.getElementById("no-imagery");
    if (state.image) { viewer.load(state.image); noImg.hidden = true; }
    else { viewer.load(null); noImg.hidden = false; }
    drawChevrons();
    var roadSectors = state.road_sectors || [];
    for (var i = 0; i < 8; i++) {
      var b = document.getElementById("move-" + i);
      if (!b) continue;
      var m = (state.moves || [])[i];
      b.classList.toggle("road", roadSectors.indexOf(i) >= 0);
      b.title = !m || m.rel_deg === null ? "No road leaves here"
        : roadSectors.indexOf(i) >= 0 ? "Walk " + NAMES[i]
        : "No road points " + NAMES[i] + ": this takes the nearest road";
    }
    var pos = document.getElementById("walk-position");
    pos.textContent = "Walked " + Math.round(state.walked_m).toLocaleString("en") + " m of " +
      Math.round(state.budget_m).toLocaleString("en") + " m";
    var bar = document.getElementById("budget-bar");
    bar.max = state.budget_m; bar.value = Math.min(state.walked_m, state.budget_m);
  }

  function fail(msg) { errorEl.textContent = msg; errorEl.hidden = false; }

  function send(action) {
    if (mode !== "task" || busy || finished) return;
    busy = true;
    errorEl.hidden = true;
    clientTs.value = String(Date.now());
    var body = new URLSearchParams(new FormData(form));
    body.set("action", String(action));
    root.classList.add("moving");
    // (form.action would be the buttons named "action": use the URL the page was given.)
    fetch(root.dataset.stepUrl, { method: "POST", body: body, credentials: "same-origin",
                         headers: { "Accept": "application/json" } })
      .then(function (r) {
        return r.json().then(function (d) { return { ok: r.ok, data: d }; },
                             function () { return { ok: false, data: { error: "The server answered " + r.status + "." } }; });
      })
      .then(function (res) {
        busy = false;
        root.classList.remove("moving");
        if (!res.ok) { fail((res.data && res.data.error) || "This step could not be saved. Please reload the page."); return; }
        if (res.data.done) {
          finished = true;
          document.getElementById("walk-position").textContent = res.data.message || "Your walk is saved.";
          window.location.assign(res.data.redirect);
          return;
        }
        state = res.data;
        show();
      })
      .catch(function () {
        busy = false;
        root.classList.remove("moving");
        fail("The connection was lost. Your walk so far is kept; please try again.");
      });
  }

  function askStop() { if (mode === "task" && !finished) { confirmBox.hidden = false; document.getElementById("stop-yes").focus(); } }
  // A focused button would take the next Enter for itself: keys belong to the walk, so let go of it.
  function unfocus() { if (document.activeElement && document.activeElement.blur) document.activeElement.blur(); }
  function cancelStop() { confirmBox.hidden = true; unfocus(); }

  // Buttons (and Enter on a focused button) come through the form: send them without a reload.
  form.addEventListener("submit", function (ev) {
    ev.preventDefault();
    var b = ev.submitter;
    if (!b) return;
    if (b.value === "8") { askStop(); return; }
    unfocus();
    send(parseInt(b.value, 10));
  });
  document.getElementById("stop-yes").addEventListener("click", function () { confirmBox.hidden = true; send(8); });
  document.getElementById("stop-no").addEventListener("click", cancelStop);

  // A click on the picture (not a drag) walks towards that direction.
  var down = null, dragged = false;
  canvas.addEventListener("pointerdown", function (e) { down = { x: e.clientX, y: e.clientY }; dragged = false; });
  canvas.addEventListener("pointermove", function (e) {
    if (!down) return;
    if (!dragged && Math.abs(e.clientX - down.x) + Math.abs(e.clientY - down.y) > 4) {
      dragged = true;
      drags.value = String((+drags.value || 0) + 1);
    }
    drawChevrons();
  });
  canvas.addEventListener("pointerup", function (e) {
    if (down && !dragged) {
      var rect = canvas.getBoundingClientRect();
      var x = (e.clientX - rect.left) * canvas.width / rect.width;
      var f = (canvas.width / 2) / Math.tan(fovDeg * Math.PI / 360);
      var rel = yawDeg() + Math.atan((x - canvas.width / 2) / f) * 180 / Math.PI;
      send(sectorOf(rel));
    }
    down = null;
    drawChevrons();
  });

  var KEYS = { "ArrowUp": 0, "ArrowRight": 2, "ArrowDown": 4, "ArrowLeft": 6 };
  document.addEventListener("keydown", function (ev) {
    if (ev.altKey || ev.ctrlKey || ev.metaKey || mode !== "task") return;
    if (!confirmBox.hidden) {
      if (ev.key === "Enter" || ev.key === "y" || ev.key === "Y") { ev.preventDefault(); confirmBox.hidden = true; send(8); }
      else if (ev.key === "Escape" || ev.key === "n" || ev.key === "N") { ev.preventDefault(); cancelStop(); }
      return;
    }
    var a = null;
    if (ev.key in KEYS) a = KEYS[ev.key];
    else if (/^[1-8]$/.test(ev.key)) a = parseInt(ev.key, 10) - 1;
    else if (ev.key === "s" || ev.key === "S" || ev.key === "Enter") {
      var t = ev.target && ev.target.tagName;
      if (ev.key === "Enter" && (t === "BUTTON" || t === "A")) return;  // a button tabbed to: Enter presses it
      ev.preventDefault(); askStop(); return;
    } else if (ev.key === "q" || ev.key === "Q" || ev.key === "e" || ev.key === "E") {
      ev.preventDefault();
      viewer.yaw += (ev.key.toLowerCase() === "e" ? 1 : -1) * Math.PI / 4;
      viewer.draw(); drawChevrons();
      return;
    }
    if (a === null) return;
    ev.preventDefault();
    var btn = document.getElementById("move-" + a);
    if (btn) { btn.classList.add("pressed"); setTimeout(function () { btn.classList.remove("pressed"); }, 150); }
    send(a);
  });

  // Keep the lease while the page is open (each step extends it too).
  if (root.dataset.heartbeat) {
    setInterval(function () {
      fetch(root.dataset.heartbeat, { method: "POST", headers: { "X-CSRF-Token": root.dataset.csrf }, credentials: "same-origin" })
        .catch(function () { /* offline for a moment: the next beat retries */ });
    }, 60000);
  }
  show();
})();
