// The 3D view's rendering without a GPU: inlined by the service into viser's page (/scene/...)
// ahead of viser's own code (backend/api/routes/scene.py).
//
// Without a GPU the browser renders WebGL in software (SwiftShader, llvmpipe) on the same CPUs
// that may run the control service. viser draws on demand: once per scene update (12/s while
// the robot moves), and every display frame while the camera is dragged. Measured here (Chromium,
// SwiftShader, 1280x800): a frame costs the GPU process ~80 ms of CPU with 4x multisampling,
// ~46 ms without, and a same-origin view shares its renderer's main thread with the console's
// live values. So where the renderer is software, the view's WebGL contexts are made without
// multisampling (edges a little jagged) and its animation frames are capped: at `software_fps`
// per second while the scene moves by itself (the robot: 6/s by default, half its updates), at
// `software_interactive_fps` while the operator moves the camera (a button held down, the wheel,
// a key, a touch) and for half a second after (the camera's damping); with a GPU nothing changes.
// On the page's URL `?maxFps=N` sets one cap for that view on any renderer (0: none),
// `?antialias=1` (or 0) its multisampling.
//
// window.__csrSceneRendering reports {renderer, software, capHz, interactiveHz, antialias} for the
// console and tests.
(() => {
  const config = JSON.parse(document.currentScript.dataset.config || "{}");
  const renderer = (() => {
    try {
      const canvas = document.createElement("canvas");
      const gl = canvas.getContext("webgl");
      if (!gl) return "";
      const info = gl.getExtension("WEBGL_debug_renderer_info");
      const name = String(gl.getParameter(info ? info.UNMASKED_RENDERER_WEBGL : gl.RENDERER));
      const lose = gl.getExtension("WEBGL_lose_context");
      if (lose) lose.loseContext();            // one probe context, given back at once
      return name;
    } catch (err) {
      return "";
    }
  })();
  const software = /swiftshader|llvmpipe|softpipe|software/i.test(renderer);
  const query = new URLSearchParams(location.search);
  const asked = query.get("maxFps");
  let capHz = software ? Number(config.software_fps || 0) : 0;
  let interactiveHz = software ? Number(config.software_interactive_fps || 0) : 0;
  if (asked !== null && asked !== "" && Number.isFinite(Number(asked)) && Number(asked) >= 0) {
    capHz = interactiveHz = Number(asked);
  }
  if (capHz > 0 && interactiveHz > 0 && interactiveHz < capHz) interactiveHz = capHz;
  const askedAntialias = query.get("antialias");
  const antialias = askedAntialias === null ? !software : askedAntialias !== "0";
  window.__csrSceneRendering = { renderer, software, capHz, interactiveHz, antialias };
  if (!antialias) {
    const getContext = HTMLCanvasElement.prototype.getContext;
    HTMLCanvasElement.prototype.getContext = function (type, attributes) {
      if (/webgl/i.test(String(type))) attributes = { ...(attributes || {}), antialias: false };
      return getContext.call(this, type, attributes);
    };
  }
  if (!(capHz > 0)) return;

  // Every callback asked for in one frame runs together at the first display frame at least one
  // interval (1/capHz, or 1/interactiveHz while the camera is moved) after the last batch was
  // due; the frames in between draw nothing.
  const nativeRequest = window.requestAnimationFrame.bind(window);
  const idleInterval = 1000 / capHz;
  const interactiveInterval = interactiveHz > 0 ? 1000 / interactiveHz : 0;
  const AFTER_INPUT_MS = 500;                    // the camera's damping goes on after the input
  const FRAME_MS = 8;                            // a wait ends this much early: the next display frame is due
  let interactingUntil = -Infinity;              // ms (performance.now, the rAF clock)
  let timer = null;                              // the wait for the next batch, when one is pending
  const interacting = () => {
    const now = performance.now();
    const started = now >= interactingUntil;
    interactingUntil = now + AFTER_INPUT_MS;
    if (started && timer !== null) {             // the camera moves: do not wait out the slow rate
      clearTimeout(timer);
      timer = null;
      nativeRequest(pump);
    }
  };
  const listen = { capture: true, passive: true };
  window.addEventListener("pointerdown", interacting, listen);
  window.addEventListener("pointermove", (ev) => { if (ev.buttons) interacting(); }, listen);
  for (const type of ["wheel", "keydown", "touchstart", "touchmove"]) {
    window.addEventListener(type, interacting, listen);
  }
  const pending = new Map();
  let nextId = 0;
  let hooked = false;
  let last = -Infinity;                          // ms (rAF clock) the last batch was due at
  const pump = (now) => {
    const interval = now < interactingUntil ? interactiveInterval : idleInterval;
    const due = last + interval;
    if (now + 1 < due) {                         // 1 ms early still counts: display frames jitter
      // wait on a timer, not frame by frame: every display frame asked for costs the page a
      // frame's work (its compositing), even when nothing is drawn
      const wait = due - now - FRAME_MS;
      if (wait > 0) {
        timer = setTimeout(() => { timer = null; nativeRequest(pump); }, wait);
      } else {
        nativeRequest(pump);
      }
      return;
    }
    last = now - due < interval ? due : now;     // on time: keep the rate; late: start again from now
    hooked = false;
    const batch = [...pending.values()];
    pending.clear();
    for (const callback of batch) {
      try {
        callback(now);
      } catch (err) {
        setTimeout(() => { throw err; });        // reported as the page's error, the batch goes on
      }
    }
  };
  window.requestAnimationFrame = (callback) => {
    const id = ++nextId;
    pending.set(id, callback);
    if (!hooked) {
      hooked = true;
      nativeRequest(pump);
    }
    return id;
  };
  window.cancelAnimationFrame = (id) => { pending.delete(id); };
})();
