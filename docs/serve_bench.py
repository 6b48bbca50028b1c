"""Benchmark of `flame serve` against the targets of docs/serve.md:

* server start to first answer (spawn of `python -m flamecli serve` to the first 200 of
  GET /health), target under 2 s;
* submit-to-first-frame overhead: the time from POST /jobs to the job's first frame file,
  minus the same render's time from spawn to first frame when run directly as
  `python -m flamecli render ...` (the render itself), target under 1 s;
* GET /health latency while every worker is busy and 50 clients poll;
* a restart with 100 queued jobs: queue 100, SIGKILL the server and its workers mid-run,
  start it again, count the jobs that finish (target: all 100);
* the same renders run by two workers here and on ``--cluster local:2`` (issue 17): the
  wall time of each and whether the frames are the same.

    python docs/serve_bench.py              # all of it, JSON on stdout (several minutes)
    python docs/serve_bench.py --jobs 20    # a shorter restart case
    python docs/serve_bench.py --screenshot docs/images/serve_page.png   # the page, in chromium

Progress goes to stderr.  Timings are wall-clock on whatever else the machine is doing:
run it on a quiet machine and read them as orders of magnitude.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from flamecli.serve.process import ServerProcess, wait_for

RENDER = {"kind": "render", "threads": 1,
          "options": {"duration": 0.1, "fps": 30, "preroll": 0.05, "size": "32x48", "renderer": "raymarch"}}
CHEAP = {"kind": "simulate", "threads": 1, "options": {"steps": 5}}


def say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _first_frame(folder: Path, t0: float, timeout: float = 300.0) -> float:
    deadline = time.perf_counter() + timeout
    while time.perf_counter() < deadline:
        try:
            if any(n.startswith("frame_") and n.endswith(".png") for n in os.listdir(folder)):
                return time.perf_counter() - t0
        except FileNotFoundError:
            pass
        time.sleep(0.005)
    raise TimeoutError(f"no frame in {folder}")


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a process so far (Linux), a measure the machine's other
    load does not inflate the way it inflates wall time."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def bench_start(root: Path, repeats: int) -> dict:
    """``python -m flamecli serve`` (serve alone: the rest of the CLI is not imported), and,
    alternating with it for a ratio on the same machine, ``python -m flamecli.cli.flame serve``,
    which imports the whole CLI first (numpy, numba, scipy), as ``flame serve`` did before."""
    runs = {"serve": ([], []), "whole_cli": ([], [])}
    for i in range(repeats):
        for name, (times, cpu) in runs.items():
            server = ServerProcess(root / f"start-{name}{i}", workers=2)
            if name == "whole_cli":
                server.argv[server.argv.index("flamecli")] = "flamecli.cli.flame"
            server.start()
            times.append(server.started_s)
            cpu.append(_cpu_seconds(server.pid))
            server.stop()
    (times, cpu), (whole, whole_cpu) = runs["serve"], runs["whole_cli"]
    return {"seconds": times, "median_s": statistics.median(times), "server_cpu_seconds": cpu,
            "median_cpu_s": statistics.median(cpu), "whole_cli_seconds": whole,
            "whole_cli_median_s": statistics.median(whole), "whole_cli_median_cpu_s": statistics.median(whole_cpu)}


def bench_overhead(root: Path, repeats: int) -> dict:
    from flamecli.runs.jobs import job_argv, validate_job

    direct, served, dispatch = [], [], []
    # the job's process at the direct run's niceness, so that only the service's own work differs
    server = ServerProcess(root / "overhead", workers=1, extra=("--threads-per-job", "1", "--job-nice", "0")).start()
    try:
        # one job first: the worker and the numba cache are warm for both kinds of run
        first = server.call("POST", "/jobs", RENDER)[1]["id"]
        wait_for(lambda: server.call("GET", f"/jobs/{first}")[1]["state"] in ("done", "failed"), 300, 0.2)
        for i in range(repeats):
            out = root / f"direct{i}"
            argv = job_argv(validate_job(RENDER), out)
            t0 = time.perf_counter()
            proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            direct.append(_first_frame(out, t0))
            proc.wait()
            t0 = time.perf_counter()
            job_id = server.call("POST", "/jobs", RENDER)[1]["id"]
            # the worker opens the run's stdout just before it starts the job's process
            wait_for(lambda: (server.data / "runs" / job_id / "stdout.json").exists(), 300, 0.002)
            dispatch.append(time.perf_counter() - t0)
            served.append(_first_frame(server.data / "jobs" / job_id, t0))
            wait_for(lambda: server.call("GET", f"/jobs/{job_id}")[1]["state"] in ("done", "failed"), 300, 0.1)
    finally:
        server.stop()
    over = [s - d for s, d in zip(served, direct)]
    return {"direct_first_frame_s": direct, "served_first_frame_s": served, "overhead_s": over,
            "median_overhead_s": statistics.median(over), "submit_to_process_start_s": dispatch,
            "median_submit_to_process_start_s": statistics.median(dispatch)}


def bench_health_under_load(root: Path, clients: int, seconds: float) -> dict:
    server = ServerProcess(root / "load", workers=2, extra=("--threads-per-job", "1")).start()
    latencies, statuses = [], []
    stop = threading.Event()
    try:
        ids = [server.call("POST", "/jobs", RENDER)[1]["id"] for _ in range(clients)]
        wait_for(lambda: server.call("GET", "/health")[1]["jobs"]["running"] == 2, 60, 0.05, "both workers busy")

        def poll(job_id):
            while not stop.is_set():
                statuses.append(server.call("GET", f"/jobs/{job_id}")[0])
                time.sleep(0.3)

        threads = [threading.Thread(target=poll, args=(i,)) for i in ids]
        for t in threads:
            t.start()
        deadline = time.perf_counter() + seconds
        busy = 0
        while time.perf_counter() < deadline:
            t0 = time.perf_counter()
            status, body = server.call("GET", "/health")
            latencies.append(time.perf_counter() - t0)
            statuses.append(status)
            busy += body["jobs"]["running"] == 2
            time.sleep(0.1)
        stop.set()
        for t in threads:
            t.join()
        for job_id in ids:
            server.call("DELETE", f"/jobs/{job_id}")
    finally:
        stop.set()
        server.stop()
    latencies.sort()
    return {"clients": clients, "samples": len(latencies), "samples_with_both_workers_busy": busy,
            "median_ms": 1e3 * statistics.median(latencies),
            "p95_ms": 1e3 * latencies[int(0.95 * (len(latencies) - 1))], "max_ms": 1e3 * latencies[-1],
            "server_errors": sum(s >= 500 for s in statuses), "requests": len(statuses)}


def bench_restart(root: Path, jobs: int) -> dict:
    data = root / "restart"
    extra = ("--threads-per-job", "1", "--lease", "3")
    a = ServerProcess(data, workers=2, extra=extra).start()
    ids = [a.call("POST", "/jobs", CHEAP)[1]["id"] for _ in range(jobs)]
    wait_for(lambda: a.call("GET", "/health")[1]["jobs"]["running"] >= 1, 60, 0.05, "a job running")
    before = a.call("GET", "/health")[1]["jobs"]
    a.kill_group()
    a.stop()
    t0 = time.perf_counter()
    b = ServerProcess(data, workers=2, extra=extra).start()
    try:
        wait_for(lambda: b.call("GET", "/health")[1]["jobs"]["done"] + b.call("GET", "/health")[1]["jobs"]["failed"]
                 >= jobs, 60 * jobs, 1.0, "every job finished")
        listed = {j["id"]: j for j in b.call("GET", "/jobs?limit=1000")[1]["jobs"]}
    finally:
        b.stop()
    return {"jobs": jobs, "at_kill": before, "done": sum(listed[i]["state"] == "done" for i in ids),
            "failed": sum(listed[i]["state"] == "failed" for i in ids), "lost": sum(i not in listed for i in ids),
            "rerun": sum(listed[i]["attempts"] > 1 for i in ids), "seconds_after_restart": time.perf_counter() - t0}


SHOT = {"kind": "render", "threads": 1, "seed": 1,
        "options": {"duration": 1, "fps": 30, "size": "128x192", "renderer": "raymarch"}}


def bench_cluster(root: Path, jobs: int) -> dict:
    """The same ``jobs`` renders (1 s at 30 fps, 128x192) through two workers running them
    here and through ``--cluster local:2``: wall time from the first submit to the last job
    done, with the server already up (the cluster's start and warm-up are reported apart)."""
    out = {}
    for name, extra in (("here", ()), ("local_cluster_2", ("--cluster", "local:2"))):
        server = ServerProcess(root / f"cluster-{name}", workers=2,
                               extra=("--threads-per-job", "1", "--job-nice", "0", *extra)).start()
        try:
            t0 = time.perf_counter()
            # a first job: the workers (and the cluster) are up and warm before the clock starts
            first = server.call("POST", "/jobs", {**SHOT, "options": {**SHOT["options"], "duration": 0.1}})[1]["id"]
            wait_for(lambda: server.call("GET", f"/jobs/{first}")[1]["state"] in ("done", "failed"), 600, 0.2)
            ready = time.perf_counter() - t0
            t0 = time.perf_counter()
            ids = [server.call("POST", "/jobs", {**SHOT, "seed": i + 1})[1]["id"] for i in range(jobs)]
            wait_for(lambda: all(server.call("GET", f"/jobs/{i}")[1]["state"] in ("done", "failed") for i in ids),
                     1800, 0.5, "every job finished")
            wall = time.perf_counter() - t0
            states = [server.call("GET", f"/jobs/{i}")[1]["state"] for i in ids]
            frames = {i: server.call("GET", f"/jobs/{i}/manifest")[1]["frames"] for i in ids}
            out[name] = {"jobs": jobs, "wall_s": wall, "first_job_ready_s": ready,
                         "done": states.count("done"), "frames": sum(len(f) for f in frames.values())}
            out[name]["_files"] = {i: [server.call("GET", f"/jobs/{i}/files/{f['file']}")[1] for f in frames[i]]
                                   for i in ids}
        finally:
            server.stop()
    here, there = out["here"].pop("_files"), out["local_cluster_2"].pop("_files")
    out["same_frames"] = [v for v in here.values()] == [v for v in there.values()]
    out["ratio_cluster_over_here"] = out["local_cluster_2"]["wall_s"] / out["here"]["wall_s"]
    return out


def screenshot(path: str) -> None:
    """The page after a finished render, in headless chromium (as tests/serve/test_serve_page.py)."""
    import shutil

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.select import Select
    from selenium.webdriver.support.ui import WebDriverWait

    profile = tempfile.mkdtemp(prefix="flame-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for arg in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
                "--window-size=760,1160", "--hide-scrollbars"):
        options.add_argument(arg)
    browser = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)
    server = ServerProcess(Path(tempfile.mkdtemp(prefix="flame-serve-shot-")), workers=1).start()
    try:
        browser.get(f"http://127.0.0.1:{server.port}/")
        WebDriverWait(browser, 30).until(lambda b: len(Select(b.find_element(By.ID, "preset")).options) > 1)
        browser.execute_script("const h = document.getElementById('knob-height'); h.value = 0.7;"
                               "h.dispatchEvent(new Event('input'));")
        for field, value in (("duration", "1"), ("size", "160x240")):
            element = browser.find_element(By.ID, field)
            element.clear()
            element.send_keys(value)
        Select(browser.find_element(By.ID, "renderer")).select_by_value("raymarch")
        browser.find_element(By.ID, "submit").click()
        WebDriverWait(browser, 600).until(lambda b: b.find_element(By.ID, "job-state").text in ("done", "failed"))
        WebDriverWait(browser, 30).until(lambda b: b.execute_script(
            "const i = document.getElementById('preview'); return i.complete && i.naturalWidth > 0"))
        time.sleep(0.5)
        browser.save_screenshot(path)
        say(f"written: {path}")
    finally:
        browser.quit()
        server.stop()
        shutil.rmtree(profile, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=100, help="jobs queued across the restart")
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--load-seconds", type=float, default=10.0)
    ap.add_argument("--cluster-jobs", type=int, default=4, help="renders of the local-vs-LocalCluster case")
    ap.add_argument("--skip", action="append", default=[],
                    choices=["start", "overhead", "health", "restart", "cluster"])
    ap.add_argument("--screenshot", metavar="FILE.png", help="only save a screenshot of the page")
    a = ap.parse_args()
    if a.screenshot:
        screenshot(a.screenshot)
        return
    root = Path(tempfile.mkdtemp(prefix="flame-serve-bench-"))
    result = {"machine": {"cpus": os.cpu_count(), "load_average": os.getloadavg()}}
    if "start" not in a.skip:
        say("start ...")
        result["start"] = bench_start(root, a.repeats)
    if "overhead" not in a.skip:
        say("submit-to-first-frame overhead ...")
        result["overhead"] = bench_overhead(root, a.repeats)
    if "health" not in a.skip:
        say("health under load ...")
        result["health_under_load"] = bench_health_under_load(root, a.clients, a.load_seconds)
    if "cluster" not in a.skip:
        say(f"{a.cluster_jobs} renders here and on --cluster local:2 ...")
        result["cluster"] = bench_cluster(root, a.cluster_jobs)
    if "restart" not in a.skip:
        say(f"restart with {a.jobs} queued jobs ...")
        result["restart"] = bench_restart(root, a.jobs)
    result["machine"]["load_average_after"] = os.getloadavg()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
