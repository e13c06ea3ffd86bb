"""The runner (policy.evaluation.runner): the plan of episodes, and rows that do not depend on the
number of workers. Ray's backend: test_ray.py; the resume through policy-eval: test_evaluate.py."""
import pytest

from policy.evaluation.protocol import EvalConfig, config_for_scenes, summarize
from policy.evaluation.runner import episode_plan, evaluate
from policy.task.scenes_file import SAMPLE, load_scenes


def test_the_plan_is_n_then_scene_or_the_scene_files_order():
    assert episode_plan(EvalConfig(objects=(3, 4), scenes_per_n=2)) == [
        (3, 0, None), (3, 1, None), (4, 0, None), (4, 1, None)]
    scenes = load_scenes(SAMPLE)
    config = config_for_scenes(EvalConfig(), str(SAMPLE), scenes)
    assert (config.objects, config.scenes_per_n) == ((3, 5), 2)
    plan = episode_plan(config, scenes)
    # the j-th scene of n objects in file order is episode (n, j)
    assert [(n, k) for n, k, _ in plan] == [(3, 0), (4, 0), (5, 0), (3, 1)]
    assert [start for _, _, start in plan] == list(scenes.scenes)


def test_scenes_without_their_config_are_refused():
    with pytest.raises(ValueError, match="config_for_scenes"):
        evaluate(EvalConfig(), progress=False, scenes=load_scenes(SAMPLE))


@pytest.mark.slow
def test_results_do_not_depend_on_workers():
    config = EvalConfig(policy="random", objects=(3, 3), scenes_per_n=2, max_pushes=2,
                        grasps_per_object=1)
    one = evaluate(config, workers=1, progress=False)
    two = evaluate(config, workers=2, progress=False)
    drop = ("wall_s",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in one] == \
        [{k: v for k, v in r.items() if k not in drop} for r in two]
    s = summarize(one)[0]
    assert s["n"] == 3 and s["scenes"] == 2 and 0 <= s["separation_success_pct"] <= 100
