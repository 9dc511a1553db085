"""Shared fixtures: the project's FMUs, built once per test session; the tuned closed loops
of the paper's cases, run once per test session (across pytest-xdist's workers)."""
from __future__ import annotations

import math
import pickle

try:
    import fcntl
except ImportError:   # not POSIX: each worker makes its own runs
    fcntl = None

import numpy as np
import pytest

from cdvsim.master import build


#: the modules whose tests run longest (5-10 s each: Dask clusters and CLI processes, the
#: figures, the full-length libcosim run), collected first: pytest-xdist hands the tests out
#: in collection order, so that a long test started last does not leave one worker running
#: alone at the end (the longest-first rule of scheduling)
LONG_FIRST = ("test_sweep_resume.py", "test_libcosim.py", "test_run_reproduce.py",
              "test_robustness.py", "test_sweep.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FIRST)))


@pytest.fixture(scope="session")
def fmu_dir(tmp_path_factory):
    """A folder holding every FMU of the project, freshly built from the sources."""
    out = tmp_path_factory.mktemp("fmus")
    build.build_all(out)
    return out


#: the length of the cached runs: the paper's horizon, whose [10, 20] s window is the headline
FULL_S = 20.0


def prefix(res: dict, t_end: float) -> dict:
    """The first t_end s of a loop.simulate_closed_loop result (a run of a shorter horizon
    gives these numbers bit for bit: nothing of a step depends on the stop time; the test of
    this is tests/test_controller_core.py, test_a_shorter_run_is_a_prefix_of_the_longer)."""
    t, failed = res["t"], float(res["failed_at"])
    if (math.isfinite(failed) and failed <= t_end + 1e-9) or t[-1] < t_end - 1e-9:
        raise ValueError(f"the cached run does not reach {t_end} s")
    n = int(np.searchsorted(t, t_end + 1e-9))   # the points t_k <= t_end
    return {k: (v[:n] if isinstance(v, np.ndarray) and v.ndim >= 1 and len(v) == len(t) else v)
            for k, v in res.items()}


@pytest.fixture(scope="session")
def closed_loop(tmp_path_factory, request):
    """closed_loop(kind, case, t_end=20.0): loop.simulate_closed_loop(kind, "tuned", case)
    (ideal sensors, h = 1 ms) cut to t_end s. Each of the six runs is made once per test
    session: the first worker to need it runs the 20 s and leaves it in a file the others
    read (a worker that finds it being made runs its own horizon instead of waiting), so
    the headline runs of tests/test_controller_core.py are also tests/test_libcosim.py's
    Gauss-Seidel references and the short ideal runs elsewhere."""
    from cdvsim.master import loop

    root = tmp_path_factory.getbasetemp()
    if hasattr(request.config, "workerinput"):   # a pytest-xdist worker: the session's
        root = root.parent                       # folder, shared by the workers
    folder = root / "closed_loop_runs"
    folder.mkdir(exist_ok=True)
    mine: dict = {}

    def get(kind: str, case: int, t_end: float = FULL_S) -> dict:
        if t_end > FULL_S:
            raise ValueError(f"t_end = {t_end} s is longer than the cached {FULL_S} s")
        key = (kind, int(case))
        res = mine.get(key)
        if res is None and fcntl is None:
            res = loop.simulate_closed_loop(kind, "tuned", case, t_end=FULL_S)
            mine[key] = res
        if res is None:
            path = folder / f"{kind}_case{case}.pickle"
            with open(folder / f"{kind}_case{case}.lock", "w") as lock:
                try:
                    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    # another worker is making it: run this horizon here rather than wait
                    # (a worker waiting on a lock is a core idle)
                    if not path.exists():
                        return loop.simulate_closed_loop(kind, "tuned", case, t_end=t_end)
                if path.exists():
                    res = pickle.loads(path.read_bytes())
                else:
                    res = loop.simulate_closed_loop(kind, "tuned", case, t_end=FULL_S)
                    tmp = path.with_suffix(".tmp")
                    tmp.write_bytes(pickle.dumps(res))
                    tmp.replace(path)
            mine[key] = res
        return res if t_end == FULL_S else prefix(res, t_end)
    return get


def pytest_configure(config):
    # The embedded LocalClusters of the sweep and robustness tests start their worker
    # processes from a forkserver that imported distributed once (per test process), not by
    # spawning interpreters that import it again for every cluster: Dask's own test suite does
    # the same. The whole suite, alternating runs before and after: 3-5 s of wall and 7-22 s
    # of machine CPU less per run (docs/cases_bench.md, seventeenth round). Only this
    # process's clusters: the CLI and `dask worker` processes the tests start keep the
    # product's default (spawn), and the tasks reach the workers pickled either way.
    import multiprocessing

    import dask
    if "forkserver" in multiprocessing.get_all_start_methods():   # not on Windows
        dask.config.set({"distributed.worker.multiprocessing-method": "forkserver"})
