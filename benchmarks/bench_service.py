"""Benchmark of the service: the control loop's timing under the web side's load, beside the
bare machine's limit.

Run: ``.venv/bin/python -m benchmarks.bench_service [--seconds 15] [--loop-rate 500] [--runs 5]``.

Prints, side by side on this machine:

- **bare**: a bare Python loop at ``SCHED_FIFO`` priority at the loop rate (the limit here),
  alone (the baseline of the idle phase) and with two CPU hogs beside it (the baseline of the
  loaded phases), and alone holding the CPU
  wake-up limit the service's loop process holds (``cpu_wake_latency_us``, 0 by default; with
  ``--idle-pollers``, its idle pollers too);
- **the service** (``csr serve``, default settings: the simulated prototype robot in dual
  loop, its loop in a real-time process of its own), in each phase of ``--seconds``:

  1. idle: no clients;
  2. load: ``--clients`` WebSocket clients streaming telemetry at 50 Hz, ``--rest-rate`` REST
     requests/s (reads, and a small joint move every 2 s);
  3. load + experiment: the same, and an experiment job computing in its subprocess;
  4. load + experiment + browser: the same, and the console in headless Chromium (when
     Chromium and Playwright are installed), as an operator's browser runs: at ``--browser-nice``
     (0), without the privilege to raise its own priority; twice: *opening* (from 3 s after its
     first frame: its processes starting, the scene's shaders compiled in software) and *open*
     (from 20 s after it, as an operator has it for hours; an experiment started again if the
     first one has ended). The console's page's own tick → page latency is printed beside (its
     first listener on the telemetry socket stamps each frame).

For each: period error p50/p99/max (between consecutive ticks' starts), tick compute p99, late
ticks (more than a period late) and overruns in the phase, recorder drops, tick → client latency
p99 and its part in the service (tick → the frame encoded, ``sent_time``; the rest is the way
through the socket and the clients' own process), and the ratio p99(service) / p99(bare) against
the bare loop on a machine in the same state: the idle phase against the bare loop alone, the
loaded ones against the bare loop with hogs. (On a virtual machine whose idle CPUs halt, the
hogs make the bare loop *better* — its CPU never has to be woken — so the bare loop with hogs is
no limit for an idle service: comparing them would measure the halting, not the service.) The
host's own jitter drifts by several times within minutes here, so both bare loops run before the
service and again after it: each phase's row is printed as it ends against the first, and again
at the end against the mean of both (the verdict's baselines). Targets: p99 ≤ 0.5 ms and ≤ 3× the
bare loop's in every phase; latency p99 ≤ 10 ms; recorder drops 0.

The host's speed drifts too (the same tick's compute p99 by 2× within half an hour here), so one
run is one draw: ``--runs N`` repeats the whole sequence and judges the targets on each figure's
median over the runs (recorder drops summed), printing the least and greatest and how many runs
met every target; ``--json FILE`` keeps every run's figures.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from benchmarks._service import (Counters, Load, bare_loop, chromium_launcher, phase_figures, processes_cpu_s,
                                 start_experiment, start_server)

CHROMIUM = os.environ.get("CSR_CHROMIUM", "/usr/bin/chromium")
CONSOLE_OPENING = "+ console opening in Chromium"     # from 3 s after its first frame: processes, shaders
CONSOLE_OPEN = "+ console open in Chromium"           # from CONSOLE_SETTLE_S: as an operator has it
CONSOLE_SETTLE_S = 20.0                               # s after its first frame: its start-up long over
TARGET_P99 = 0.5e-3
TARGET_RATIO = 3.0
TARGET_LATENCY = 10e-3


# In the console's page: each telemetry frame's tick publication (``wall_time``) to the page's
# receipt of it, s, as the page's first listener on the telemetry socket sees it
CONSOLE_LATENCY_JS = r"""(() => {
  const Native = window.WebSocket;
  window.csrBenchLatencies = [];
  window.WebSocket = class extends Native {
    constructor(url, protocols) {
      super(url, protocols);
      if (!String(url).includes("/api/telemetry")) return;
      this.addEventListener("message", (e) => {
        const now = (performance.timeOrigin + performance.now()) / 1000;
        const m = typeof e.data === "string" && /"wall_time":([-0-9.eE+]+)/.exec(e.data);
        if (m && window.csrBenchLatencies.length < 1e6) window.csrBenchLatencies.push(now - Number(m[1]));
      });
    }
  };
})();"""


class BrowserConsole:
    """The console's page in Chromium, and the latencies its telemetry frames arrived with."""

    def __init__(self, page):
        self.page = page

    def take_latencies(self) -> list[float]:
        """The frames' tick → page latencies (s) since the last call."""
        return self.page.evaluate("window.csrBenchLatencies.splice(0)")


@contextmanager
def console_in_chromium(server, nice: int = 0):
    """The console open in headless Chromium (software WebGL) at ``nice``, signed in; yields a
    :class:`BrowserConsole`, or a string: why it cannot run."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        yield "Playwright is not installed"
        return
    if not (os.path.isfile(CHROMIUM) or shutil.which(CHROMIUM)):
        yield f"no Chromium at {CHROMIUM}"
        return
    with tempfile.TemporaryDirectory() as tmp, sync_playwright() as p:
        launcher = chromium_launcher(Path(tmp), CHROMIUM, nice)           # as an operator's browser runs
        browser = p.chromium.launch(executable_path=str(launcher),
                                    args=["--headless=new", "--no-sandbox", "--disable-gpu"])
        try:
            context = browser.new_context(viewport={"width": 1280, "height": 800})
            context.add_init_script(f"sessionStorage.setItem('csr.token', {server.token!r});"
                                    "localStorage.setItem('csr.operator', 'bench-browser');")
            context.add_init_script(CONSOLE_LATENCY_JS)
            page = context.new_page()
            page.goto(server.url + "/?sceneHost=localhost")
            page.wait_for_function("window.csrConsole && window.csrConsole.snap !== null", timeout=60_000)
            yield BrowserConsole(page)
        finally:
            browser.close()


def _ms(x: float) -> str:
    return f"{x * 1e3:7.3f}"


def row(name: str, f: dict, bare_p99: float | None) -> str:
    text = (f"{name:<30} {_ms(f['error_p50'])} {_ms(f['error_p99'])} {_ms(f['error_max'])} "
            f"{_ms(f.get('compute_p99', float('nan')))} {f.get('late', 0):6d} {f.get('overruns_in_phase', 0):6d} "
            f"{f.get('recorder_dropped', 0):6d}")
    text += f" {_ms(f['latency_p99'])}" if "latency_p99" in f else f" {'-':>7}"
    text += f" {_ms(f['service_latency_p99'])}" if "service_latency_p99" in f else f" {'-':>7}"
    text += f" {f['error_p99'] / bare_p99:6.1f}x" if bare_p99 else f" {'-':>7}"
    return text


def misses(f: dict, ratio: float) -> list[str]:
    """What one phase's figures ``f`` miss of the targets, its p99 being ``ratio`` times the bare
    loop's; [] when every target is met."""
    bad = []
    if f["error_p99"] > TARGET_P99:
        bad.append(f"p99 {f['error_p99'] * 1e3:.2f} ms > {TARGET_P99 * 1e3:g} ms")
    if ratio > TARGET_RATIO:
        bad.append(f"{ratio:.1f}x the bare loop > {TARGET_RATIO:g}x")
    if f.get("recorder_dropped", 0):
        bad.append(f"{f['recorder_dropped']} recorder drops")
    if f.get("latency_p99", 0) > TARGET_LATENCY:
        bad.append(f"latency p99 {f['latency_p99'] * 1e3:.1f} ms > {TARGET_LATENCY * 1e3:g} ms")
    return bad


def verdict(missed: dict[str, list[str]]) -> str:
    """One line per phase: ``missed`` maps each phase to its :func:`misses`."""
    return "\n".join(f"  {name}: " + ("targets met" if not bad else "NOT met: " + "; ".join(bad))
                     for name, bad in missed.items())


SUMMARY_FIGURES = ("error_p99", "ratio", "latency_p99", "service_latency_p99")   # medians over the runs


def summarise(runs: list[dict]) -> dict:
    """Each phase's figures over ``runs`` (:func:`one_run`'s): for each of :data:`SUMMARY_FIGURES`
    its median, least and greatest; the recorder drops summed; ``runs_met`` how many runs met
    every target in the phase; ``median_misses`` what the medians miss (the verdict)."""
    out = {}
    for name in runs[0]["phases"]:
        rows = [r["phases"][name] | {"ratio": r["phases"][name]["error_p99"] / r["baselines"][name]}
                for r in runs if name in r["phases"]]
        phase = {"runs": len(rows), "runs_met": sum(not r["misses"][name] for r in runs if name in r["misses"]),
                 "recorder_dropped": int(sum(f.get("recorder_dropped", 0) for f in rows))}
        for key in SUMMARY_FIGURES:
            values = [f[key] for f in rows if key in f]
            if values:
                phase[key] = {"median": float(np.median(values)), "min": float(min(values)),
                              "max": float(max(values))}
        median = {key: phase[key]["median"] for key in SUMMARY_FIGURES if key in phase}
        phase["median_misses"] = misses(median | {"recorder_dropped": phase["recorder_dropped"]}, median["ratio"])
        out[name] = phase
    return out


def print_summary(summary: dict, runs: int) -> None:
    """The medians over the runs (least-greatest beside), and the verdict on them."""
    def cell(phase: dict, key: str, form: str, scale: float = 1e3) -> str:
        v = phase.get(key)
        if v is None:
            return "-"
        low, mid, high = (form.format(v[k] * scale) for k in ("min", "median", "max"))
        return f"{mid} ({low}-{high})"

    ms = "{:.1f}"
    print(f"\nover {runs} runs, median (least-greatest):")
    print(f"{'':30} {'period error p99 ms':>24} {'ratio to bare':>20} {'latency p99 ms':>20} {'of it service':>20} "
          f"{'drops':>6} {'runs met':>9}")
    for name, phase in summary.items():
        print(f"{name:<30} {cell(phase, 'error_p99', '{:.3f}'):>24} {cell(phase, 'ratio', '{:.1f}x', 1.0):>20} "
              f"{cell(phase, 'latency_p99', ms):>20} {cell(phase, 'service_latency_p99', ms):>20} "
              f"{phase['recorder_dropped']:>6} {phase['runs_met']:>4} of {phase['runs']}")
    print("targets on the medians (p99 <= 0.5 ms, <= 3x the bare loop, latency p99 <= 10 ms, no drops):")
    print(verdict({name: phase["median_misses"] for name, phase in summary.items()}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="length of each phase, s")
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--rest-rate", type=float, default=30.0, help="REST requests per second")
    ap.add_argument("--loop-rate", type=float, default=500.0, help="control loop rate, Hz")
    ap.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority of the loops")
    ap.add_argument("--no-browser", action="store_true", help="skip the Chromium phase")
    ap.add_argument("--browser-nice", type=int, default=0, help="Chromium's nice value (0: as an operator's "
                    "browser runs; it never gets CAP_SYS_NICE)")
    ap.add_argument("--client-processes", type=int, default=0, help="run the WebSocket clients in this many "
                    "processes of their own, as browsers are (0: in the benchmark's process)")
    ap.add_argument("--idle-pollers", action="store_true", help="the service's loop process (and the bare loop "
                    "beside it) keeps its CPUs from halting by idle-priority pollers (Settings.idle_pollers)")
    ap.add_argument("--runs", type=int, default=1, help="run the whole sequence this many times and judge the "
                    "targets on each figure's median over the runs (this host's speed drifts by up to 2x "
                    "within minutes: one run is one draw)")
    ap.add_argument("--json", metavar="FILE", help="write every run's figures and the summary to FILE")
    args = ap.parse_args()
    if args.runs < 1:
        ap.error(f"--runs must be at least 1, not {args.runs}")

    where = (f"in {args.client_processes} processes of their own" if args.client_processes > 0
             else "in the benchmark's process")
    print(f"service benchmark: loop at {args.loop_rate:g} Hz, {args.seconds:g} s per phase, {os.cpu_count()} CPUs, "
          f"{args.clients} WebSocket clients {where}" + (f", {args.runs} runs" if args.runs > 1 else ""))
    runs = []
    for k in range(args.runs):
        if args.runs > 1:
            print(f"\n--- run {k + 1} of {args.runs} ({time.strftime('%H:%M:%S')})")
        runs.append(one_run(args))
    summary = summarise(runs) if args.runs > 1 else None
    if summary is not None:
        print_summary(summary, args.runs)
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "runs": runs, "summary": summary}, indent=1))


def one_run(args) -> dict:
    """One sequence (the bare loops, the service's phases, the bare loops again), printed as it
    goes; returns its figures: ``phases`` (name: :func:`phase_figures`), ``baselines`` (name: the
    bare loop's p99, s), ``console`` (name: the console page's latency p50, p99 s and frames/s),
    ``browser_cpus`` (name: CPUs Chromium used), ``misses`` (name: what missed, [] if none),
    ``trips`` and ``rest_errors``."""
    rate = args.loop_rate
    bare = bare_loop(rate, args.seconds, args.priority)
    bare_hogs = bare_loop(rate, args.seconds, args.priority, hogs=2)
    bare_wake = bare_loop(rate, args.seconds, args.priority, wake_latency_us=0, idle_pollers=args.idle_pollers)
    print(f"{'':30} {'period error, ms':^23} {'compute':>7} {'late':>6} {'overr.':>6} {'drops':>6} "
          f"{'latency':>7} {'service':>7} {'ratio':>7}")
    print(f"{'':30} {'p50':>7} {'p99':>7} {'max':>7} {'p99 ms':>7} {'':6} {'':6} {'':6} {'p99 ms':>7} "
          f"{'p99 ms':>7} {'to bare':>7}")
    print(row(f"bare loop ({bare['policy']})", bare, None))
    print(row("bare loop + 2 CPU hogs", bare_hogs, None))
    print(row("bare loop, CPU wake <= 0 us" + (" + pollers" if args.idle_pollers else ""), bare_wake, None))
    # the verdict's baselines: the bare loop alone for the idle phase, with hogs for the loaded
    # ones, each measured before the service and again after it (the host's own jitter drifts by
    # several times within minutes here); their means
    reference, idle_reference = bare_hogs["error_p99"], bare["error_p99"]

    phases: dict[str, dict] = {}
    console_latency = {}                     # phase: (p50, p99 s, frames/s) of the console's page in it
    browser_cpus = {}                        # phase: CPUs all of Chromium's processes used in it
    env = {"CSR_LOOP_RATE_HZ": str(rate), "CSR_LOOP_PRIORITY": str(args.priority),
           "CSR_TELEMETRY_RATE_HZ": str(min(50.0, rate)), "CSR_IDLE_POLLERS": str(args.idle_pollers).lower()}
    with start_server(env) as server:
        time.sleep(2.0)
        health = server.get("/api/health")
        rt = (health.get("loop_process") or {}).get("realtime") or {}
        print(f"{'':30} (service loop: {rt.get('policy')} {rt.get('priority')}, memory locked "
              f"{rt.get('memory_locked')}, CPU wake limit {rt.get('cpu_wake_latency_us')} us, "
              f"idle pollers on CPUs {rt.get('idle_pollers') or 'none'}, refused: {rt.get('refused') or 'nothing'})")

        before = Counters.read(server)
        time.sleep(args.seconds)
        phases["idle"] = phase_figures(server, args.seconds, before)
        print(row("service: idle", phases["idle"], idle_reference))

        load = Load(server, args.clients, args.rest_rate, client_processes=args.client_processes).start()
        try:
            time.sleep(1.0)
            load.reset()
            before = Counters.read(server)
            time.sleep(args.seconds)
            name = f"+ {args.clients} WS + {args.rest_rate:g} REST/s"
            phases[name] = phase_figures(server, args.seconds, before, load.latencies, load.service_latencies)
            print(row(name, phases[name], reference))
            frames_per_client = load.frames / args.clients / args.seconds

            experiment = start_experiment(server)
            time.sleep(2.0)                                   # its subprocess up and computing
            load.reset()
            before = Counters.read(server)
            time.sleep(args.seconds)
            phases["+ experiment job"] = phase_figures(server, args.seconds, before, load.latencies,
                                                       load.service_latencies)
            print(row("+ experiment job", phases["+ experiment job"], reference))

            if not args.no_browser:
                with console_in_chromium(server, args.browser_nice) as console:
                    if isinstance(console, str):
                        print(f"{'+ console in Chromium':<30} skipped: {console}")
                    else:
                        def window(name: str) -> None:
                            load.reset()
                            console.take_latencies()
                            before = Counters.read(server)
                            browser_cpu = processes_cpu_s("chrom")
                            time.sleep(args.seconds)
                            browser_cpus[name] = (processes_cpu_s("chrom") - browser_cpu) / args.seconds
                            phases[name] = phase_figures(server, args.seconds, before, load.latencies,
                                                         load.service_latencies)
                            in_page = np.asarray(console.take_latencies(), dtype=float)
                            print(row(name, phases[name], reference))
                            if len(in_page):
                                console_latency[name] = (float(np.median(in_page)), float(np.percentile(in_page, 99)),
                                                         len(in_page) / args.seconds)

                        time.sleep(3.0)
                        window(CONSOLE_OPENING)
                        time.sleep(max(CONSOLE_SETTLE_S - 3.0 - args.seconds, 0.0))
                        if server.get(f"/api/jobs/{experiment}")["state"] not in ("queued", "running"):
                            start_experiment(server)                  # the same load: an experiment computing
                            time.sleep(2.0)
                        window(CONSOLE_OPEN)
        finally:
            load.stop()
        state = server.get("/api/state")["snapshot"]
    bare_after = bare_loop(rate, args.seconds, args.priority)
    bare_hogs_after = bare_loop(rate, args.seconds, args.priority, hogs=2)
    print(row("bare loop, after", bare_after, None))
    print(row("bare loop + 2 CPU hogs, after", bare_hogs_after, None))
    reference = 0.5 * (bare_hogs["error_p99"] + bare_hogs_after["error_p99"])
    idle_reference = 0.5 * (bare["error_p99"] + bare_after["error_p99"])
    baselines = {name: idle_reference if name == "idle" else reference for name in phases}
    print(f"{'':30} baselines, p99 mean of before and after: bare loop {idle_reference * 1e3:.3f} ms (idle), "
          f"+ 2 CPU hogs {reference * 1e3:.3f} ms (loaded)")
    for name, f in phases.items():
        print(row(name, f, baselines[name]))
    print(f"{'':30} (idle against the bare loop with hogs: {phases['idle']['error_p99'] / reference:.1f}x)")
    for name, (p50, p99, fps) in console_latency.items():
        print(f"the console's own page ({name.lstrip('+ ')}): tick → page latency p50 {p50 * 1e3:.1f} ms, "
              f"p99 {p99 * 1e3:.1f} ms ({fps:.1f} frames/s); Chromium used {browser_cpus[name]:.2f} CPUs")
    print(f"telemetry: {frames_per_client:.1f} frames/s per client in the load phase; REST errors: "
          f"{len(load.errors)}{' (' + load.errors[0] + ')' if load.errors else ''}")
    print(f"loop state at the end: {state['state']}; trips: {[t['code'] for t in state['trips']] or 'none'}")
    print("targets (p99 <= 0.5 ms, <= 3x the bare loop in the same state of the machine, latency p99 <= 10 ms, "
          "no drops):")
    missed = {name: misses(f, f["error_p99"] / baselines[name]) for name, f in phases.items()}
    print(verdict(missed))
    return {"phases": phases, "baselines": baselines, "console": console_latency, "browser_cpus": browser_cpus,
            "misses": missed, "trips": [t["code"] for t in state["trips"]], "rest_errors": len(load.errors)}


if __name__ == "__main__":
    main()
