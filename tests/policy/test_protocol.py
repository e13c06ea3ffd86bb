"""The evaluation protocol (policy.evaluation.protocol) on scripted episodes and constructed rows:
a push-out, multi-lifts, the grasp budget, the grasp ratio and the summary per n, exact numbers."""
from types import SimpleNamespace

import numpy as np
import pytest

from policy.evaluation.protocol import (PUSHES_STD_DDOF, EvalConfig, grasp_ratio, run_episode,
                                        summarize)
from policy.task.actions import Action


class ScriptedEnv:
    """Stands in for PushGraspEnv: each step plays the next event of a script, ``separated``
    (S = 1 from then on), ``out`` (an object leaves the table: a push-out) or ``lifted`` (the
    0-based objects a grasp removes). The episode ends as the real one does: push-out, empty."""

    def __init__(self, n, script):
        from chid.scenes import SceneSpec

        self.n, self.script = n, list(script)
        self.catalogue, self.spec = None, SceneSpec("fixed", (0.5, 0.0), ())
        self.sim = SimpleNamespace(steps=0, poses=lambda: np.zeros((0, 7)),
                                   respawn_poses=lambda: np.zeros((0, 7)),
                                   out_of_workspace=lambda: np.array(self.outs, bool))

    def reset(self, seed, n, scene):
        assert n == self.n
        self.seed, self.done, self.sep, self.left, self.outs = 7, False, False, n, [False] * n
        self.observation = self._observe()
        return self.observation

    def _observe(self):
        return SimpleNamespace(score=1.0 if self.sep else 0.3, out=any(self.outs),
                               num_objects=self.left)

    def separated(self):
        return self.sep

    def step(self, action):
        event = self.script.pop(0)
        self.sep = event.get("separated", self.sep)
        if event.get("out"):
            self.outs[self.outs.index(False)] = True
        lifted = event.get("lifted", ())
        for _ in lifted:
            self.left -= 1
            self.outs.pop()
        self.observation = self._observe()
        reason = "push-out" if self.observation.out else "empty" if self.left == 0 else ""
        self.done = bool(reason)
        return SimpleNamespace(reward=0.0, observation=self.observation,
                               info={"outcome": "done", "reason": reason, "lifted": lifted})


class AlwaysActs:
    name = "scripted"

    def reset(self, rng):
        pass

    def select(self, obs, kind):
        return Action(kind, (0, 0), 0)


def scripted_row(n, script, **config):
    env = ScriptedEnv(n, script)
    row = run_episode(env, AlwaysActs(), EvalConfig(**config), n, 0)
    assert not env.script, "the episode stopped before the script's end"
    return row


def test_a_push_out_fails_separation_keeps_its_pushes_and_charges_every_object():
    # the second push separates the rest but pushes one object off the table: the episode ends
    row = scripted_row(3, [{}, {"separated": True, "out": True}])
    assert row["end"] == "push-out" and row["pushes"] == 2
    assert row["separated"] is False and row["success"] is False
    assert (row["grasp_attempts"], row["grasped"], row["unlifted"], row["objects_out"]) == (0, 0, 3, 1)
    assert row["grasp_ratio"] == 0.0


def test_a_multi_lift_counts_both_objects_and_is_counted_itself():
    row = scripted_row(3, [{"separated": True}, {"lifted": (0, 1)}, {"lifted": (0,)}])
    assert row["success"] is True and row["pushes"] == 1 and row["end"] == "empty"
    assert (row["grasp_attempts"], row["grasped"], row["multi_lifts"], row["unlifted"]) == (2, 3, 1, 0)
    assert row["grasp_ratio"] == 1.5                  # objects per attempt, as the paper counts


def test_objects_left_when_the_grasp_budget_runs_out_count_as_failed_attempts():
    row = scripted_row(3, [{"separated": True}, {"lifted": (0,)}, {}, {}], grasps_per_object=1)
    assert (row["grasp_attempts"], row["grasped"], row["unlifted"]) == (3, 1, 2)
    assert row["grasp_ratio"] == pytest.approx(1 / 5)
    late = scripted_row(3, [{}] * 7 + [{"separated": True}], max_pushes=8, grasps_per_object=0)
    assert late["separated"] is True and late["success"] is False    # 8 pushes > 2n = 6


def test_grasp_ratio_is_objects_over_attempts_plus_unlifted_objects():
    assert grasp_ratio(3, 3, 3) == 1.0 and grasp_ratio(4, 8, 4) == 0.5   # the paper's n / attempts
    assert grasp_ratio(3, 6, 2) == pytest.approx(2 / 7)
    assert grasp_ratio(3, 0, 0) == 0.0 and grasp_ratio(3, 2, 3) == 1.5
    for bad in ((3, 2, 4), (3, -1, 0), (0, 0, 0)):
        with pytest.raises(ValueError):
            grasp_ratio(*bad)


def row(n, pushes=0, attempts=0, grasped=0, success=False, multi=0, end="", out=0):
    return {"policy": "p", "n": n, "pushes": pushes, "grasp_attempts": attempts,
            "grasped": grasped, "success": success, "multi_lifts": multi, "end": end,
            "objects_out": out}


def test_summary_is_the_mean_of_the_tests_ratios_with_the_pooled_figure_beside_it():
    s, = summarize([row(4, attempts=4, grasped=4, success=True), row(4, attempts=8, grasped=4)])
    assert s["grasp_success_pct"] == pytest.approx(75.0)            # (1 + 0.5) / 2
    assert s["grasp_success_pooled_pct"] == pytest.approx(100 * 8 / 12)
    assert s["separation_success_pct"] == 50.0 and s["scenes"] == 2


def test_summary_pushes_std_is_the_population_std():
    s, = summarize([row(3, pushes=p) for p in (1, 2, 3, 6)])
    assert s["pushes_mean"] == 3.0
    assert s["pushes_std"] == pytest.approx((14 / 4) ** 0.5)        # ddof 0, not (14 / 3) ** 0.5
    assert PUSHES_STD_DDOF == 0


def test_summary_of_scripted_episodes_counts_push_outs_unlifted_objects_and_multi_lifts():
    rows = [scripted_row(3, [{}, {"separated": True, "out": True}]),
            scripted_row(3, [{"separated": True}, {"lifted": (0, 1)}, {"lifted": (0,)}]),
            scripted_row(3, [{"separated": True}, {"lifted": (0,)}, {}, {}], grasps_per_object=1),
            scripted_row(5, [{"separated": True}] + [{"lifted": (0,)}] * 5)]
    three, five = summarize(rows)
    assert three["separation_success_pct"] == pytest.approx(200 / 3)
    assert three["pushes_mean"] == pytest.approx(4 / 3)
    assert three["pushes_std"] == pytest.approx(np.std([2, 1, 1]))
    assert three["grasp_success_pct"] == pytest.approx(100 * (0 + 1.5 + 0.2) / 3)
    assert three["grasp_success_pooled_pct"] == pytest.approx(100 * 4 / 5)
    assert (three["grasp_attempts"], three["grasped"], three["unlifted"], three["multi_lifts"],
            three["push_outs"], three["objects_out"]) == (5, 4, 5, 1, 1, 1)
    assert (five["grasp_success_pct"], five["multi_lifts"], five["unlifted"]) == (100.0, 0, 0)
