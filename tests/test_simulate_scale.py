"""Simulation at scale (issue 19): workers that behave (capped, stopped by Ctrl-C/SIGTERM, dying
with their parent), the same sessions on Dask (a LocalCluster, a real `dask scheduler` with `dask
worker`s, a killed worker), sweeps, the progress bar, and `--child-model`."""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import pty
import re
import signal
import socket
import struct
import subprocess
import sys
import termios
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import psutil
import pytest

from conftest import CLI, REPO, SCENARIOS, free_port, nao_session, wait_until
from runtime.core.errors import UserError
from runtime.sim.batch import CHUNK_MAX, SimulationSpec, parse_profiles, run_simulation
from runtime.sim.workers import JOBS_PER_CPU, cap_jobs, usable_cpus

SMOKE = (SCENARIOS / "smoke.toml").resolve()
STORYTELLING = (SCENARIOS / "storytelling.toml").resolve()
UNIFORM = parse_profiles("uniform")
STUDY = REPO / "runtime" / "planning" / "study.json"


def _json(done: subprocess.CompletedProcess[str]) -> dict[str, Any]:
    assert done.returncode == 0, done.stderr
    return dict(json.loads(done.stdout))


def _gone(pids: list[int]) -> bool:
    """Every process is gone (a zombie waiting for init to reap it has exited too)."""
    for pid in pids:
        try:
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                return False
        except psutil.NoSuchProcess:
            pass
    return True


# --- 4. workers that behave ------------------------------------------------------------------------

def test_jobs_are_capped_at_the_children_and_a_multiple_of_the_cpus() -> None:
    limit = JOBS_PER_CPU * usable_cpus()
    done = nao_session("simulate", str(SMOKE), "--children", "4", "--jobs", "10000", "--seed", "1", "--json")
    capped = min(4, limit)  # at the children, or at the CPUs on a 1-CPU machine
    assert f"--jobs 10000 capped at {capped}" in done.stderr
    assert _json(done)["jobs"] == capped and _json(done)["sessions"] == 4
    jobs, why = cap_jobs(10_000, 100_000)
    assert jobs == limit and why is not None and "CPUs" in why
    assert cap_jobs(2, 100) == (2, None)
    assert cap_jobs(limit, 100_000) == (limit, None)  # the limit itself is allowed
    jobs, why = cap_jobs(3 * limit, 2 * limit)  # more jobs than sessions, more sessions than the limit
    assert jobs == limit and why is not None and "CPUs" in why
    assert cap_jobs(8, 3, asked="--cluster local:8") == (3, "--cluster local:8 capped at 3: one worker per session "
                                                         "is the most that helps")
    with pytest.raises(UserError, match="--jobs: must be at least 1"):
        run_simulation(SimulationSpec(scenario=SMOKE), 2, profiles=UNIFORM, jobs=0)  # the library's own check


def test_the_tally_counts_what_each_child_did() -> None:
    """Outcomes, true profiles and the assessment's agreement, against the children themselves."""
    result = run_simulation(SimulationSpec(scenario=SMOKE), 40, profiles=UNIFORM, seed=6, jobs=2)
    children = result.children
    assert [c.index for c in children] == list(range(40))
    assert result.outcomes() == {"finished": 40}
    for task, feature in (("JATT", "RJA"), ("NAME", "RNA")):
        same = sum(c.assessed is not None and c.assessed[feature] == c.profile[task] for c in children)
        assert result.assessment_agreement()[feature] == same / 40
        levels = [c.profile[task] for c in children]
        assert result.profile_counts()[task] == {level: levels.count(level) for level in sorted(set(levels))}
    assert 0 < result.assessment_agreement()["RJA"] < 1  # neither all nor none: the comparison is seen to work


@contextlib.contextmanager
def _in_own_group(*args: str) -> Iterator[subprocess.Popen[str]]:
    """The command in a process group of its own, as a terminal runs it; whatever happens in the
    test, nothing of it is left running afterwards."""
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()


def _interrupt(proc: subprocess.Popen[str], how: str = "ctrl-c") -> tuple[str, str]:
    """Ctrl-C as a terminal sends it (to the whole foreground group), SIGTERM to the group (as
    `timeout` sends it) or to the command;
    its output once it has stopped. Generous: how fast it stops is not what is tested (a loaded
    CI machine took > 15 s)."""
    if how == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)
    elif how == "group-sigterm":
        os.killpg(proc.pid, signal.SIGTERM)
    else:
        proc.send_signal(signal.SIGTERM)
    return proc.communicate(timeout=90)


@contextlib.contextmanager
def _batch(tmp_path: Path, jobs: int = 2) -> Iterator[tuple[subprocess.Popen[str], list[int]]]:
    """A long simulate in its own process group (as a terminal runs it), once its workers are up
    and a chunk is complete and handed back: each worker has at most one chunk under way, whose
    logs appear as its sessions start, so after `jobs` chunks' worth of logs one chunk is complete;
    one chunk's worth more is the time to hand it back."""
    logs = tmp_path / "logs"
    with _in_own_group("simulate", str(SMOKE), "--children", "100000", "--jobs", str(jobs), "--seed", "3",
                       "--record", str(logs)) as proc:
        parent = psutil.Process(proc.pid)
        workers: list[int] = []
        if jobs > 1:  # --jobs 1 runs the sessions in the process itself
            assert wait_until(lambda: len(parent.children()) == jobs, timeout=60), "the workers did not start"
            workers = [c.pid for c in parent.children()]
        one_chunk_back = (jobs + 1) * CHUNK_MAX
        assert wait_until(lambda: len(list(logs.glob("*.mcap"))) > one_chunk_back, timeout=120, interval=0.2)
        yield proc, workers


@pytest.mark.parametrize("how, jobs", [("ctrl-c", 2), ("sigterm", 2), ("ctrl-c", 1), ("sigterm", 1)])
def test_ctrl_c_and_sigterm_stop_every_worker_and_print_what_was_completed(tmp_path: Path, how: str,
                                                                           jobs: int) -> None:
    with _batch(tmp_path, jobs) as (proc, workers):
        out, err = _interrupt(proc, how)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert "interrupted after" in err and "of 100000 sessions" in err
    completed = int(err.split("interrupted after ")[1].split()[0])
    assert completed > 0 and f"simulated {completed} sessions" in out
    assert "mean" in out or "average" in out  # the metrics table of what was completed
    assert wait_until(lambda: _gone(workers), timeout=5), "a worker outlived the stop"


def test_ctrl_c_on_a_local_cluster_stops_it_without_a_worker_traceback(tmp_path: Path) -> None:
    """The terminal sends SIGINT to the whole group, the cluster's worker processes included: they
    must leave it to this process (no KeyboardInterrupt traceback of theirs on the user's terminal)."""
    logs = tmp_path / "logs"
    with _in_own_group("simulate", str(SMOKE), "--children", "100000", "--cluster", "local:2", "--seed", "3",
                       "--record", str(logs)) as proc:
        parent = psutil.Process(proc.pid)
        assert wait_until(lambda: len(list(logs.glob("*.mcap"))) > 2 * CHUNK_MAX, timeout=120, interval=0.2), \
            "no sessions ran on the cluster"  # the workers at work
        workers = [c.pid for c in parent.children(recursive=True)]
        listening = {c.laddr.ip for p in (parent, *parent.children(recursive=True))
                     for c in p.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN}
        out, err = _interrupt(proc)
    assert listening == {"127.0.0.1"}, listening  # scheduler, workers and dashboard: loopback only
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert "interrupted" in err
    assert wait_until(lambda: _gone(workers), timeout=15), "a cluster process outlived the stop"


def _stuck(item: int) -> int:
    """A worker's item that never ends and ignores SIGTERM (a session hung in a C call, say)."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    while True:
        time.sleep(1.0)


def test_a_stopped_run_kills_a_worker_that_does_not_stop_when_asked() -> None:
    import multiprocessing

    from runtime.sim.workers import STOP_GRACE_S, LocalProcesses

    before = set(multiprocessing.active_children())
    workers: list[int] = []
    interrupted: list[float] = []

    def interrupt(signum: int, frame: object) -> None:
        workers.extend(p.pid for p in multiprocessing.active_children() if p not in before)
        interrupted.append(time.monotonic())
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGALRM, interrupt)
    try:
        with pytest.raises(KeyboardInterrupt):
            signal.setitimer(signal.ITIMER_REAL, 3.0)  # Ctrl-C while the parent waits for results
            list(LocalProcesses(2).map_unordered(_stuck, range(4)))
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert len(workers) == 2, workers
    assert wait_until(lambda: _gone(workers), timeout=STOP_GRACE_S + 5), "a stuck worker outlived the stop"
    assert time.monotonic() - interrupted[0] < STOP_GRACE_S + 5


def test_sigterm_to_the_group_while_a_local_cluster_starts_is_an_interruption() -> None:
    """`timeout` and batch systems signal the whole group: the cluster's workers die as they start;
    the command says it was interrupted (exit 130), no traceback, nothing left."""
    with _in_own_group("simulate", str(SMOKE), "--children", "100000", "--cluster", "local:2") as proc:
        parent = psutil.Process(proc.pid)
        assert wait_until(lambda: len(parent.children(recursive=True)) >= 2, timeout=60, interval=0.05)
        started = [c.pid for c in parent.children(recursive=True)]
        out, err = _interrupt(proc, "group-sigterm")
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err, err
    assert wait_until(lambda: _gone(started), timeout=15)


def test_workers_die_with_their_parent_even_when_it_is_killed(tmp_path: Path) -> None:
    with _batch(tmp_path) as (proc, workers):
        proc.kill()  # SIGKILL: no handler, no cleanup in the parent
        try:
            proc.wait(timeout=10)  # (not communicate: orphaned workers would hold its pipes open)
            assert wait_until(lambda: _gone(workers), timeout=5), "workers were orphaned"
        finally:
            for pid in workers:  # a failed test must not leave them running the 100,000 children
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)


# --- 2. the same sessions on Dask ---------------------------------------------------------------------

def test_a_local_cluster_gives_the_metrics_of_jobs_1() -> None:
    args = ["simulate", str(STORYTELLING), "--children", "24", "--seed", "19", "--json"]
    alone = _json(nao_session(*args, "--jobs", "1"))
    cluster = _json(nao_session(*args, "--cluster", "local:2", timeout=180))
    assert cluster["metrics"] == alone["metrics"] and cluster["metrics"]
    for key in ("outcomes", "true_profiles", "assessed_equals_true", "sessions"):
        assert cluster[key] == alone[key]
    assert cluster["jobs"] == 2


def _listening(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
    except OSError:
        return False
    return True


@pytest.fixture
def dask_scheduler(tmp_path: Path) -> Iterator[str]:
    """A real `dask scheduler` with two single-threaded `dask worker`s (the project on their path)."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parent.parent),
                                                       os.environ.get("PYTHONPATH", "")])}
    started = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--port", str(port), "--no-dashboard"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=tmp_path)]
    try:
        started.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--nworkers", "2",
                                         "--nthreads", "1", "--no-dashboard"], stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL, env=env, cwd=tmp_path))
        assert wait_until(lambda: _listening(port), timeout=120), "the scheduler did not start"
        yield address
    finally:
        for proc in reversed(started):
            proc.terminate()
        for proc in reversed(started):
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()


def test_an_existing_scheduler_runs_the_same_sessions_and_records_where_told(dask_scheduler: str,
                                                                              tmp_path: Path) -> None:
    from runtime.sim.cluster import DaskCluster, parse_cluster

    with DaskCluster(parse_cluster(dask_scheduler)) as cluster:  # waits for a worker
        assert wait_until(lambda: cluster.workers == 2, timeout=60)
        with pytest.raises(UserError, match="nowhere is not a folder on this worker"):
            cluster.check_paths([SMOKE], [tmp_path / "nowhere"])
        with pytest.raises(UserError, match="kernel cannot write into it: .* on this worker"):
            cluster.check_paths([SMOKE], [Path("/sys/kernel")])  # refused even to root, as a read-only share
        with pytest.raises(UserError, match="none.toml is not a file on this worker"):
            cluster.check_paths([tmp_path / "none.toml"], [])
        with pytest.raises(UserError, match="mem cannot read: .* on this worker"):
            cluster.check_paths([Path("/proc/self/mem")], [])  # a file even root cannot read
    args = ["simulate", str(SMOKE), "--children", "12", "--seed", "5", "--json"]
    alone = _json(nao_session(*args))
    logs = tmp_path / "logs"
    remote = _json(nao_session(*args, "--cluster", dask_scheduler, "--record", str(logs), timeout=180))
    assert remote["metrics"] == alone["metrics"] and remote["outcomes"] == {"finished": 12}
    assert sorted(Path(p).parent for p in remote["logs"]) == [logs.resolve()] * 12
    assert len(list(logs.glob("*.mcap"))) == 12


def test_a_killed_worker_changes_nothing() -> None:
    """A real LocalCluster; one worker process is SIGKILLed after the first results: Dask reruns its
    chunks on the other (and on the restarted one), and the metrics equal those of one process."""
    from distributed import Client, LocalCluster

    from runtime.sim.cluster import ClusterAddress, DaskCluster

    spec = SimulationSpec(scenario=SMOKE)
    alone = run_simulation(spec, 120, profiles=UNIFORM, seed=8, keep=False)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as local, \
            Client(local) as spy, DaskCluster(ClusterAddress(None, local.scheduler_address)) as cluster:
        pids = spy.run(os.getpid)
        killed: list[int] = []

        def kill_once(sessions: int) -> None:
            if not killed:
                killed.append(next(iter(pids.values())))
                os.kill(killed[0], signal.SIGKILL)

        result = run_simulation(spec, 120, profiles=UNIFORM, seed=8, runner=cluster, keep=False, progress=kill_once)
    assert len(killed) == 1 and _gone(killed), "no worker was killed, or it survived"
    assert result.sessions == 120 and not result.interrupted
    assert result.metrics.rows() == alone.metrics.rows()
    assert result.outcomes() == alone.outcomes() and result.profile_counts() == alone.profile_counts()


@pytest.mark.parametrize("peer", ["nobody", "silent", "http"])
def test_an_unreachable_scheduler_is_a_clear_error_soon(peer: str) -> None:
    """Nothing listening; a listener that accepts and never answers (distributed alone waits for its
    handshake for ever); a port that answers something else (an HTTP server, such as a dashboard)."""
    import http.server
    import socket
    import threading

    with contextlib.ExitStack() as stack:
        if peer == "nobody":
            port = free_port()
        elif peer == "silent":
            listener = stack.enter_context(socket.create_server(("127.0.0.1", 0)))
            port = listener.getsockname()[1]
        else:
            server = http.server.HTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
            threading.Thread(target=server.serve_forever, daemon=True).start()
            stack.callback(server.shutdown)
            port = server.server_address[1]
        started = time.monotonic()
        done = nao_session("simulate", str(SMOKE), "--children", "2", "--cluster", f"tcp://127.0.0.1:{port}",
                           timeout=60)
        elapsed = time.monotonic() - started
    assert done.returncode == 2, done.stderr
    assert f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port}" in done.stderr and "Traceback" not in done.stderr
    assert elapsed < 10 + 5, elapsed  # the 10 s, plus a loaded machine's interpreter start and imports


def test_scheduler_addresses_a_lab_writes_are_understood() -> None:
    from runtime.sim.cluster import parse_cluster

    for address in ("tcp://scheduler.lab:8786", "tcp://10.0.0.5:8786", "tcp://[::1]:8786", "tcp://[fe80::1]:1"):
        assert parse_cluster(f" {address} ").address == address
    assert parse_cluster("local:3").local_workers == 3


@pytest.mark.parametrize("extra, message", [
    (["--cluster", "lokal:2"], "expected local, local:N or tcp://HOST:PORT"),
    (["--cluster", "local:0"], "at least 1 worker"),
    (["--cluster", "local", "--jobs", "2"], "not allowed with argument"),
    (["--cluster", "tcp://[::1:8786"], "expected local, local:N or tcp://HOST:PORT"),
])
def test_bad_cluster_options(extra: list[str], message: str) -> None:
    done = nao_session("simulate", str(SMOKE), "--children", "2", *extra)
    assert done.returncode == 2 and message in done.stderr, done.stderr


# --- 3. sweeps ---------------------------------------------------------------------------------------

def _sweep_file(tmp_path: Path, grid: str, sweep: str = "") -> Path:
    """A sweep of the storytelling scenario, 6 children, seed 3; `sweep`: more [sweep] lines, or
    lines that replace those two."""
    keys = {"children": "children = 6", "seed": "seed = 3"}
    lines = [line for line in sweep.splitlines() if line.strip()]
    for line in lines:
        keys.pop(line.split("=")[0].strip(), None)
    head = "\n".join([f'scenario = "{STORYTELLING}"', *keys.values(), *lines])
    path = tmp_path / "sweep.toml"
    path.write_text(f"[sweep]\n{head}\n[grid]\n{grid}\n", encoding="utf-8")
    return path


@pytest.mark.parametrize("jobs", [2, 1])
def test_a_sweep_cut_short_has_the_same_children_in_every_cell(tmp_path: Path, jobs: int) -> None:
    """The cells run interleaved, a range of children at a time: Ctrl-C mid-sweep reports every
    cell with the same children (same count, every assessment as in the first cell), exit 130."""
    path = tmp_path / "long.toml"
    path.write_text(f'[sweep]\nscenario = "{SMOKE}"\nchildren = 100000\nseed = 5\n'
                    '[grid]\nmodes = ["therapy,explore", "explore,therapy", "explore,explore"]\n', encoding="utf-8")
    with _in_own_group("sweep", str(path), "--json", "--jobs", str(jobs)) as proc:
        time.sleep(8.0)  # thousands of the smoke scenario's sessions, even on a loaded machine
        out, err = _interrupt(proc)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "every cell has the same" in err
    report = json.loads(out)
    cells = report["cells"]
    counts = {c["sessions"] for c in cells}
    assert len(cells) == 3 and len(counts) == 1, counts
    done = counts.pop()
    assert 0 < done < 100000
    assert (report["children"], report["interrupted_after"], report["requested"]) == (done, done, 100000)
    assert [c["assessment_differs"] for c in cells] == [None, 0, 0]


def test_a_sweep_on_a_local_cluster_equals_the_sweep_in_one_process(tmp_path: Path) -> None:
    """The interleaved cells' chunks go to Dask workers and come back tagged with their cell."""
    path = tmp_path / "cells.toml"
    path.write_text(f'[sweep]\nscenario = "{SMOKE}"\nchildren = 30\nseed = 4\n'
                    '[grid]\nmodes = ["therapy,explore", "explore,explore"]\n', encoding="utf-8")
    cluster = _json(nao_session("sweep", str(path), "--json", "--cluster", "local:2", timeout=180))
    alone = _json(nao_session("sweep", str(path), "--json", "--jobs", "1"))
    assert [c["sessions"] for c in cluster["cells"]] == [30, 30]
    assert [c["metrics"] for c in cluster["cells"]] == [c["metrics"] for c in alone["cells"]]
    assert [c["assessment_differs"] for c in cluster["cells"]] == [None, 0]


def test_every_cell_of_a_sweep_is_the_simulation_with_its_options(tmp_path: Path) -> None:
    params = STUDY
    other = tmp_path / "other.json"  # the same weights under another name: a second value of the axis
    other.write_text(params.read_text(encoding="utf-8"), encoding="utf-8")
    path = _sweep_file(tmp_path, f'modes = ["therapy,explore", "optimal,explore"]\nprofiles = ["uniform", "JATT=4,NAME=4"]\n'
                                 f'params = ["{params}", "{other}"]')
    out = _json(nao_session("sweep", str(path), "--json", "--jobs", "2"))
    cells = out["cells"]
    # --params plans mode optimal only: the cells without it run once, with "params" null
    assert [(c["modes"], c["profiles"], c["params"]) for c in cells] == [
        ("therapy,explore", "uniform", None), ("therapy,explore", "JATT=4,NAME=4", None),
        ("optimal,explore", "uniform", str(params)), ("optimal,explore", "uniform", str(other)),
        ("optimal,explore", "JATT=4,NAME=4", str(params)), ("optimal,explore", "JATT=4,NAME=4", str(other))]
    for cell in cells:
        args = ["simulate", str(STORYTELLING), "--children", "6", "--seed", "3", "--json", "--modes", cell["modes"],
                "--profiles", cell["profiles"]]
        if "optimal" in cell["modes"]:
            args += ["--params", cell["params"]]
        alone = _json(nao_session(*args))["metrics"]
        assert [{k: row[k] for k in alone[0]} for row in cell["metrics"]] == alone, cell  # sweep adds the Δ
    csv_path = tmp_path / "cells.csv"
    done = nao_session("sweep", str(path), "--csv", str(csv_path))
    assert done.returncode == 0, done.stderr
    lines = csv_path.read_text(encoding="utf-8").splitlines()
    assert lines[0].startswith("modes,profiles,params,mode,task,")
    assert len(lines) - 1 == sum(len(c["metrics"]) for c in cells)


def test_paired_differences_are_against_the_optimal_cell_of_the_same_children(tmp_path: Path) -> None:
    """Each cell's Δ cost is against mode optimal's row of the cell with the same profiles, child
    for child (the paired mean of the differences is the difference of the two cells' costs)."""
    path = _sweep_file(tmp_path, 'modes = ["optimal,explore", "therapy,explore"]\nprofiles = ["uniform", "JATT=4,NAME=4"]')
    cells = _json(nao_session("sweep", str(path), "--json", "--jobs", "2"))["cells"]
    assert [c["assessment_differs"] for c in cells] == [None, None, 0, 0]
    optimal = {(c["profiles"], row["task"]): row["expected_cost"]
               for c in cells for row in c["metrics"] if row["mode"] == "optimal"}
    checked = 0
    for cell in cells:
        for row in cell["metrics"]:
            if row["mode"] in ("optimal", "assess"):
                assert row["delta_cost_vs_optimal"] is None
                continue
            reference = optimal[(cell["profiles"], row["task"])]
            assert row["delta_cost_vs_optimal"] == pytest.approx(row["expected_cost"] - reference, abs=1e-6), row
            checked += 1
    assert checked == 12  # per profiles: explore beside optimal, therapy and explore beside it; two tasks each


def test_children_who_differ_are_seen_to_differ() -> None:
    """The common-random-numbers check can fail: two simulations of other children differ."""
    from runtime.sim.sweep import Cell, swept_cells

    spec = SimulationSpec(scenario=SMOKE)
    one, other = (run_simulation(spec, 12, profiles=UNIFORM, seed=seed, keep=False, per_child=True) for seed in (1, 2))
    cell = Cell({"modes": None}, spec, UNIFORM)
    first, second = swept_cells([(cell, one), (cell, other)])
    assert first.assessment_differs is None and second.assessment_differs is not None
    assess = [key for key in one.metrics.cells() if key[0] == "assess"]
    differ = {i for key in assess for i, counts in one.metrics.per_child(key).items()
              if other.metrics.per_child(key).get(i) != counts}
    assert second.assessment_differs == len(differ) > 0  # children, not children × tasks
    same = run_simulation(spec, 12, profiles=UNIFORM, seed=1, keep=False, per_child=True)
    assert swept_cells([(cell, one), (cell, same)])[1].assessment_differs == 0


def test_a_sweeps_child_model_is_every_cells_and_the_command_line_overrides_it(tmp_path: Path) -> None:
    study = STUDY
    harder = json.loads(study.read_text(encoding="utf-8"))
    for task in harder["tasks"].values():
        task["models"]["basic"]["weights"][0] -= 2.0  # every child far less likely to respond
    model = tmp_path / "harder.json"
    model.write_text(json.dumps(harder), encoding="utf-8")
    path = _sweep_file(tmp_path, 'modes = ["therapy,explore"]', 'child_model = "harder.json"')
    swept = _json(nao_session("sweep", str(path), "--json"))["cells"][0]["metrics"]
    simulate = ["simulate", str(STORYTELLING), "--children", "6", "--seed", "3", "--json", "--modes", "therapy,explore"]
    alone = _json(nao_session(*simulate, "--child-model", str(model)))["metrics"]
    default = _json(nao_session(*simulate))["metrics"]
    assert alone != default  # the model matters
    assert [{k: row[k] for k in alone[0]} for row in swept] == alone
    overridden = _json(nao_session("sweep", str(path), "--json", "--child-model", str(study)))["cells"][0]["metrics"]
    assert [{k: row[k] for k in default[0]} for row in overridden] == default


def test_the_study_sweep_reports_costs_intervals_and_paired_differences(tmp_path: Path) -> None:
    """A real `sweep` of the study's four modes (scenarios/adaptive_study.sweep.toml with fewer
    children) from the CLI: the new columns in --json, --csv and the text; child i is the same
    child in every cell; --jobs 1 and 2 give the same numbers."""
    study = (SCENARIOS / "adaptive_study.sweep.toml").read_text(encoding="utf-8")
    path = tmp_path / "study.sweep.toml"
    path.write_text(study.replace("children = 10000", "children = 8").replace(
        'scenario = "planning_study.toml"', f'scenario = "{(SCENARIOS / "planning_study.toml").resolve()}"'),
        encoding="utf-8")
    out = _json(nao_session("sweep", str(path), "--json", "--jobs", "2", timeout=300))
    cells = {c["modes"]: c for c in out["cells"]}
    assert list(cells) == ["therapy", "explore", "optimal", "adaptive"] and out["children"] == 8
    rows = {(c, r["mode"], r["task"]): r for c, cell in cells.items() for r in cell["metrics"]}
    reward = 950
    for (cell, mode, task), row in rows.items():
        assert row["children"] == 8 and row["n"] == (4 if mode == "assess" else 8) * 8
        # Σ c(a_t) − R·[success] per instance: between −R + the cheapest action and 4 × the dearest
        assert -reward < row["expected_cost"] < 4 * 75 and row["expected_cost_ci"] > 0
        for key in ("within_2_ci", "mean_trials_ci"):
            assert row[key] is not None and row[key] >= 0
        if mode in ("assess", "optimal"):
            assert row["delta_cost_vs_optimal"] is None
        else:  # paired on the same children: the Δ is the difference of the two estimates
            optimal = rows[("optimal", "optimal", task)]
            assert row["delta_cost_vs_optimal"] == pytest.approx(row["expected_cost"] - optimal["expected_cost"])
            assert row["delta_cost_vs_optimal_ci"] > 0
    for mode in ("assess",):  # the assessment is the same children's in every cell
        for task in ("JATT", "NAME"):
            assert len({json.dumps(rows[(c, mode, task)]) for c in cells}) == 1
    assert [c["assessment_differs"] for c in cells.values()] == [None, 0, 0, 0]
    alone = _json(nao_session("sweep", str(path), "--json", "--jobs", "1", timeout=300))
    assert [c["metrics"] for c in alone["cells"]] == [c["metrics"] for c in out["cells"]]
    csv_path = tmp_path / "study.csv"
    assert nao_session("sweep", str(path), "--csv", str(csv_path), "--jobs", "2", timeout=300).returncode == 0
    import csv

    table = list(csv.DictReader(csv_path.open(encoding="utf-8")))
    assert len(table) == len(rows)
    for line in table:
        row = rows[(line["modes"], line["mode"], line["task"])]
        assert float(line["expected_cost"]) == pytest.approx(row["expected_cost"])
        assert float(line["expected_cost_ci"]) == pytest.approx(row["expected_cost_ci"])
        assert (line["delta_cost_vs_optimal"] == "") == (row["delta_cost_vs_optimal"] is None)
    text = nao_session("sweep", str(path), "--jobs", "2", timeout=300)
    assert text.returncode == 0, text.stderr
    adaptive = rows[("adaptive", "adaptive", "JATT")]
    assert f"{adaptive['expected_cost']:.1f} ± {adaptive['expected_cost_ci']:.1f}" in text.stdout
    assert f"{adaptive['delta_cost_vs_optimal']:+.1f} ± {adaptive['delta_cost_vs_optimal_ci']:.1f}" in text.stdout
    assert "Δ cost vs optimal (paired)" in text.stdout
    assert text.stdout.count("(common random numbers): yes") == 3


@pytest.mark.parametrize("grid, sweep, message", [
    ('modes = ["therapy"]\ncolours = ["red"]', "", "grid.colours"),
    ('modes = ["therapy"]', "childs = 3", "sweep.childs"),
    ("", "", "the grid is empty"),
    ("modes = []", "", "grid.modes: is an empty list"),
    ('modes = ["therapy", "fastest"]', "", "grid.modes[1]: 'fastest'"),
    ('profiles = ["uniform", "JATT=7"]', "", "grid.profiles[1]: 'JATT=7'"),
    ('params = ["nothing.json"]', "", "grid.params[0]"),
    (f'modes = ["optimal"]\nparams = ["{"x" * 300}"]', "", "grid.params[0]: file not found"),  # a name too long
    ('params = ["../../runtime/planning/study.json"]', "", "grid.params: no cell plans with them"),
    ('modes = ["therapy", "explore", "therapy"]', "", "grid.modes[2]: 'therapy' is 'therapy' again (grid.modes[0])"),
    ('modes = ["therapy, explore", "Therapy,Explore"]', "", "grid.modes[1]: 'Therapy,Explore' is 'therapy, explore'"),
    ('profiles = ["JATT=2,NAME=uniform", "NAME=uniform;JATT=2"]', "", "grid.profiles[1]: 'NAME=uniform;JATT=2' is"),
    ('modes = ["therapy"]', 'child_model = "corrupt.json"', "sweep.toml: sweep.child_model: "),
    ('modes = ["therapy"]', "children = 0", "sweep.children"),
    ('modes = ["therapy"]', "seed = -1", "sweep.seed"),
])
def test_bad_sweeps_are_refused_before_any_session(tmp_path: Path, grid: str, sweep: str, message: str) -> None:
    (tmp_path / "corrupt.json").write_text("{oops", encoding="utf-8")
    path = _sweep_file(tmp_path, grid, sweep)
    if "study.json" in grid:  # a real file, in a grid whose (default) modes have no optimal
        path.write_text(path.read_text().replace("../../runtime/planning/study.json", str(STUDY)), encoding="utf-8")
    text = path.read_text(encoding="utf-8").replace("children = 6", "children = 100000")  # any session: a timeout
    path.write_text(text, encoding="utf-8")
    done = nao_session("sweep", str(path), "--json", timeout=60)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and "sweep.toml" in done.stderr and "Traceback" not in done.stderr, done.stderr
    assert done.stdout == ""


# --- 5. the progress bar --------------------------------------------------------------------------------

def test_progress_bar_on_a_terminal_only() -> None:
    args = [*CLI, "simulate", str(SMOKE), "--children", "300", "--seed", "1", "--jobs", "2", "--json"]
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # a terminal has a size
    seen: list[bytes] = []

    def read_terminal() -> None:
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # the terminal closed with the process
                return
            if not chunk:
                return
            seen.append(chunk)

    reader = threading.Thread(target=read_terminal, daemon=True)
    reader.start()
    try:
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=slave, text=True)
        os.close(slave)
        out, _ = proc.communicate(timeout=120)
        reader.join(timeout=10)
    finally:
        os.close(master)
    assert proc.returncode == 0 and json.loads(out)["sessions"] == 300
    bar = b"".join(seen).decode("utf-8", "replace")
    assert "/300" in bar and "session" in bar and "%" in bar, bar
    shown = [int(n) for n in re.findall(r"\b(\d+)/300\b", bar)]
    assert max(shown) > 0, bar  # the bar moved: sessions were counted as their chunks came in
    piped = nao_session("simulate", str(SMOKE), "--children", "30", "--seed", "1", "--jobs", "2", "--json")
    assert piped.returncode == 0 and piped.stderr == ""


# --- 6. simulated children like the lab's own ----------------------------------------------------------

def test_child_model_from_fit(tmp_path: Path) -> None:
    default = ["simulate", str(SMOKE), "--children", "20", "--seed", "4", "--json"]
    basic = _json(nao_session(*default))
    study = STUDY
    assert _json(nao_session(*default, "--child-model", str(study)))["metrics"] == basic["metrics"]  # its first: basic
    logs = tmp_path / "logs"
    _json(nao_session("simulate", str(STORYTELLING), "--children", "40", "--seed", "2", "--record", str(logs),
                      "--json", "--jobs", "2"))
    fitted = tmp_path / "trial.json"
    done = nao_session("fit", *map(str, sorted(logs.glob("*.mcap"))), "--modes", "assess,therapy,explore", "--model",
                       "trial", "--profile", "simulated", "--out", str(fitted))
    assert done.returncode == 0, done.stderr
    model = json.loads(fitted.read_text(encoding="utf-8"))
    assert list(model["tasks"]["JATT"]["models"]) == ["trial"]
    recorded = tmp_path / "again"
    run = _json(nao_session(*default, "--child-model", str(fitted), "--record", str(recorded)))
    assert run["outcomes"] == {"finished": 20}
    assert run["metrics"] != basic["metrics"]  # another response model, other answers
    from runtime.log.reader import read_log

    first = read_log(sorted(recorded.glob("*.mcap"))[0])
    assert first.session["sim_child_model"] == str(fitted.resolve())


@pytest.mark.parametrize("content, message", [(None, "file not found"), ("{}", "tasks")])
def test_bad_child_models(tmp_path: Path, content: str | None, message: str) -> None:
    path = tmp_path / "model.json"
    if content is not None:
        path.write_text(content, encoding="utf-8")
    done = nao_session("simulate", str(SMOKE), "--children", "2", "--child-model", str(path))
    assert done.returncode == 2 and message in done.stderr and "model.json" in done.stderr, done.stderr
