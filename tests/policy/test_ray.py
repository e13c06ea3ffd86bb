"""policy-eval --backend ray: the local backend's results, a dead worker's episode run again and
kept once, and one clear line where Ray is missing. The cluster: tests/ray_cluster.py."""
import csv
import sys

import pytest

from policy.cli.evaluate import eval_main as cli
from policy.evaluation.protocol import EvalConfig
from policy.evaluation.report import write_results
from policy.evaluation.runner import evaluate_episodes
from tests.ray_cluster import needs_ray

# The suite runs on several workers (pyproject's addopts): these tests share one worker, so one
# Ray cluster serves them all.
pytestmark = pytest.mark.xdist_group("ray")

# Three episodes of n = 3 on a tiny budget: on 2 CPUs one worker plays two of them.
ARGS = ["--policy", "random", "--objects", "3", "3", "--scenes-per-n", "3", "--max-pushes", "2",
        "--grasps-per-object", "1", "--no-progress"]
CONFIG = EvalConfig(policy="random", objects=(3, 3), scenes_per_n=3, max_pushes=2,
                    grasps_per_object=1)


def _episodes(folder) -> list[dict]:
    """episodes.csv without its one timing column."""
    with open(folder / "episodes.csv") as f:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]


def _same_results(a, b) -> None:
    assert (a / "results.csv").read_text() == (b / "results.csv").read_text()
    assert (a / "table.md").read_text() == (b / "table.md").read_text()
    assert _episodes(a) == _episodes(b)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The run on this process (the local backend), its output folder."""
    out = tmp_path_factory.mktemp("eval") / "local"
    assert cli([*ARGS, "--out", str(out)]) == 0
    return out


# --- without a cluster ----------------------------------------------------------------------------

def test_without_ray_the_backend_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    assert cli([*ARGS, "--out", str(tmp_path / "x"), "--backend", "ray"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'pip install -e ".[ray]"' in err, err
    assert err.startswith("policy-eval: error: the Ray backend needs Ray")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, message", [
    (["--address", "auto"], "--address needs --backend ray"),
    (["--backend", "ray", "--workers", "2"], "--workers is for --backend local"),
])
def test_ray_options_without_the_ray_backend_are_refused(tmp_path, capsys, args, message):
    assert cli([*ARGS, "--out", str(tmp_path / "x"), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


def test_a_ray_backend_takes_no_workers():
    from chid.ray_tasks import RayTasks
    with pytest.raises(ValueError, match="workers is the local pool's"):
        evaluate_episodes(CONFIG, workers=2, backend=RayTasks())


# --- on a local cluster ---------------------------------------------------------------------------

@needs_ray
@pytest.mark.slow
def test_cli_on_a_running_cluster_gives_the_local_backends_results(ray_cluster, local_run,
                                                                  tmp_path, capsys):
    out = tmp_path / "ray"
    assert cli([*ARGS, "--out", str(out), "--backend", "ray", "--address", ray_cluster.address]) == 0
    assert "on the Ray cluster" in capsys.readouterr().err
    _same_results(out, local_run)
    assert len(_episodes(out)) == 3


def _faulty_workers(marks: str, die_before: tuple[int, ...], die_after: tuple[int, ...]):
    """A Ray ``worker_process_setup_hook``: each worker wraps ``policy.evaluation.runner.play_episode``
    so that every call leaves a mark in ``marks``; the first attempt of a scene in
    ``die_before`` kills its worker before playing, of one in ``die_after`` once played."""
    def hook():
        import os
        import time
        from pathlib import Path

        import policy.evaluation.runner as ev

        real = ev.play_episode

        def play_episode(env, policy, config, n, scene, start=None):
            first = not any(Path(marks).glob(f"scene-{scene}-*"))
            (Path(marks) / f"scene-{scene}-{os.getpid()}-{time.monotonic_ns()}").touch()
            if first and scene in die_before:
                os._exit(1)
            result = real(env, policy, config, n, scene, start)
            if first and scene in die_after:
                os._exit(1)
            return result

        ev.play_episode = play_episode
    return hook


@needs_ray
@pytest.mark.slow
def test_an_episode_whose_worker_died_runs_again_and_counts_once(ray_cluster, local_run,
                                                                 tmp_path):
    from chid.ray_tasks import RayTasks

    marks = tmp_path / "marks"
    marks.mkdir()
    hook = _faulty_workers(str(marks), die_before=(1,), die_after=(2,))
    ray_cluster.ray.init(address=ray_cluster.address,
                         runtime_env={"worker_process_setup_hook": hook}, log_to_driver=False)
    try:
        results = evaluate_episodes(CONFIG, progress=False, backend=RayTasks(max_retries=2))
    finally:
        ray_cluster.ray.shutdown()
    attempts = sorted(p.name.split("-")[1] for p in marks.iterdir())
    assert attempts == ["0", "1", "1", "2", "2"]  # 1 and 2 died once and ran again
    rows = [row for row, _ in results]
    assert [(r["n"], r["scene"]) for r in rows] == [(3, 0), (3, 1), (3, 2)]  # each once, in order
    write_results(rows, tmp_path / "ray", CONFIG, "policy-eval")
    _same_results(tmp_path / "ray", local_run)


@needs_ray
@pytest.mark.slow
def test_an_episode_that_keeps_killing_its_worker_fails_in_one_line(ray_cluster, tmp_path):
    from chid.ray_tasks import ClusterError, RayTasks

    marks = tmp_path / "marks"
    marks.mkdir()
    hook = _faulty_workers(str(marks), die_before=(0,), die_after=())
    ray_cluster.ray.init(address=ray_cluster.address,
                         runtime_env={"worker_process_setup_hook": hook}, log_to_driver=False)
    config = EvalConfig(policy="random", objects=(3, 3), scenes_per_n=1, max_pushes=1,
                        grasps_per_object=1)
    try:
        with pytest.raises(ClusterError) as e:
            evaluate_episodes(config, progress=False, backend=RayTasks(max_retries=0))
    finally:
        ray_cluster.ray.shutdown()
    message = str(e.value)
    assert message.startswith("episode n = 3, scene 0 failed on the Ray cluster (")
    assert "\n" not in message
    assert [p.name.split("-")[1] for p in marks.iterdir()] == ["0"]  # no retry with 0 retries
