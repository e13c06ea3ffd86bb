"""Benchmark scene files: the format table, exact round trips, the shipped sample,
every refusal in one line, and policy-eval --save-scenes / --scenes reproducing starting poses."""
import csv
import dataclasses
import hashlib
import json

import numpy as np
import pytest

from chid.catalogue import load_catalogue
from chid.geometry import quaternion_matrix
from chid.sim import Simulation
from policy.task.env import EnvConfig, PushGraspEnv
from policy.cli.evaluate import eval_main as cli
from policy.task.scenes_file import (FIELD_BY_PATH, FIELDS, FORMAT, SAMPLE, TYPES, VERSION,
                                BenchmarkScene, SceneObject, ScenesFileError,
                                load_scenes, scene_from_sim, write_scenes)


@pytest.fixture(scope="module")
def env():
    sim = Simulation()
    yield PushGraspEnv(sim, load_catalogue(None), EnvConfig())
    sim.close()


def sample_doc() -> dict:
    return json.loads(SAMPLE.read_text())


def yaws(poses: np.ndarray) -> np.ndarray:
    return np.array([np.arctan2(r[1, 0], r[0, 0]) for r in map(quaternion_matrix, poses[:, 3:])])


def test_the_fields_table_declares_every_field_under_a_declared_list():
    # docs/scene-files.md is made from it (tests/test_docs.py checks that it is current)
    assert {f.path for f in FIELDS} >= {"format", "version", "scenes[].objects[].kind",
                                        "scenes[].objects[].pose"}
    assert all(f.type in TYPES and (f.parent == "" or f.parent[:-2] in FIELD_BY_PATH)
               for f in FIELDS)                        # every field hangs under a declared list


def test_the_sample_loads_and_writing_it_back_gives_the_same_bytes(tmp_path):
    loaded = load_scenes(SAMPLE)
    assert [(s.name, s.n) for s in loaded.scenes] == [
        ("n3-scene0", 3), ("n4-scene0", 4), ("n5-scene0", 5), ("three-long-in-a-row", 3)]
    assert loaded.catalogue is None
    assert loaded.sha256 == hashlib.sha256(SAMPLE.read_bytes()).hexdigest()
    assert loaded.scenes[3].objects[0] == SceneObject("remote_control", (1.0, 1.0, 1.0),
                                                      (0.15, 0.15, 0.18), (0.5, -0.0585, 0.0))
    copy_path = tmp_path / "copy.json"
    write_scenes(copy_path, loaded.scenes)
    assert copy_path.read_bytes() == SAMPLE.read_bytes()       # floats survive exactly
    assert load_scenes(copy_path).scenes == loaded.scenes
    assert list(tmp_path.iterdir()) == [copy_path]             # no temporary file left


def _edit(doc, where, value):
    """Set the item of ``doc`` at the key path ``where`` to ``value`` (:data:`_DELETE` removes it)."""
    *keys, last = where
    for k in keys:
        doc = doc[k]
    if value is _DELETE:
        del doc[last]
    else:
        doc[last] = value


_DELETE = object()
_OBJ = ("scenes", 0, "objects", 0)


@pytest.mark.parametrize("edit, message", [
    ((("format",), "chid-push-pairs"), "not a benchmark scene file (format 'chid-push-pairs'"),
    ((("version",), 3), "scene file version 3; this toolkit reads versions 1, 2"),
    ((("version",), _DELETE), "scene file version None"),
    ((_OBJ + ("kind",), "spaceship"), "scenes[0].objects[0].kind: unknown kind 'spaceship'; known: "),
    ((_OBJ + ("mass",), 0.2), "scenes[0].objects[0]: unknown field 'mass'; known: kind, scale"),
    ((_OBJ + ("pose",), _DELETE), "scenes[0].objects[0]: missing field 'pose'"),
    ((_OBJ + ("pose",), [0.5, 0.0]), "scenes[0].objects[0].pose: must be a list of 3 numbers"),
    ((_OBJ + ("scale",), [True, 1, 1]), "scenes[0].objects[0].scale: must be a list of 3 numbers"),
    ((_OBJ + ("scale",), [1, 1, 0]), "scale: each number must be [0.25, 4], got [1, 1, 0]"),
    ((_OBJ + ("color",), [0.5, 1.5, 0.5]), "color: each number must be [0, 1]"),
    ((_OBJ + ("kind",), 3), "scenes[0].objects[0].kind: must be a string, got 3"),
    ((("scenes", 0, "objects"), []), "scenes[0].objects: must be a non-empty list"),
    ((("scenes",), []), "scenes: must be a non-empty list"),
    ((("scenes", 1, "name"), "n3-scene0"), "scenes[1].name: 'n3-scene0' names two scenes"),
    ((_OBJ + ("pose",), [0.12, 0.0, 0.0]), "scenes[0].objects[0].pose: the object's footprint is "
                                           "not on the mapped table"),
    ((("catalogue",), "absent-manifest.json"), "catalogue: manifest "),
])
def test_a_bad_scene_file_is_one_clear_error(tmp_path, edit, message):
    doc = sample_doc()
    _edit(doc, *edit)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ScenesFileError) as e:
        load_scenes(path)
    assert message in str(e.value) and str(e.value).startswith(f"{path}: ")
    assert "\n" not in str(e.value)


def test_overlapping_objects_are_refused_with_the_pair_and_depth(tmp_path):
    doc = sample_doc()
    row = doc["scenes"][3]["objects"]        # remote, butter pack, flashlight, 2 mm apart in y
    row[1]["pose"] = [0.5, -0.0385, 0.0]     # the butter pack 18.5 mm into the remote control
    path = tmp_path / "overlap.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ScenesFileError, match=r"scenes\[3\] \('three-long-in-a-row'\): objects 0 "
                                              r"and 1 overlap by 2\d\.\d mm as the simulator "
                                              r"measures it \(their 1 mm collision margins "
                                              r"included; at most 2 mm\)"):
        load_scenes(path)


@pytest.mark.parametrize("text, message", [
    ("{not json", "not valid JSON: "),
    ('[1, 2]', "not a benchmark scene file (format 'list'"),
    (SAMPLE.read_text().replace("0.4516137370217386", "NaN", 1), "NaN is not a number JSON allows"),
    (b"\xff\xfe{}", "not UTF-8 text"),
    (SAMPLE.read_text().replace('"kind": "tea_cup"', '"kind": "tea_cup", "kind": "orange"', 1),
     "key 'kind' appears twice in one object"),
    (SAMPLE.read_text().replace("0.4516137370217386", "1" + "0" * 400, 1), "must be finite"),
])
def test_text_that_is_not_a_scene_document_is_one_clear_error(tmp_path, text, message):
    path = tmp_path / "bad.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ScenesFileError) as e:
        load_scenes(path)
    assert message in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ScenesFileError, match="no such file"):
        load_scenes(tmp_path / "absent.json")


def test_a_settled_seeded_scene_replays_at_the_same_poses(env, tmp_path):
    """scene_from_sim after reset, written and read back, then reset_to: the same start, to
    within 0.5 mm and 0.5 deg (the replay settles again), the same kinds, sizes and colours."""
    for n, k in ((3, 0), (6, 2)):
        env.reset(0, n, k)
        before, spec = env.sim.poses(), env.spec
        path = tmp_path / f"n{n}.json"
        write_scenes(path, [scene_from_sim(env.sim, spec, env.catalogue, "s", "test")])
        scene = load_scenes(path).scenes[0]
        replayed = scene.spec(env.catalogue)
        assert [(o.kind, o.scale, o.color) for o in replayed.objects] == \
            [(o.kind, o.scale, o.color) for o in spec.objects]
        env.reset_to(replayed, scene.poses())
        after = env.sim.poses()
        assert np.abs(after[:, :2] - before[:, :2]).max() < 5e-4
        dyaw = (yaws(after) - yaws(before) + np.pi) % (2 * np.pi) - np.pi
        assert np.degrees(np.abs(dyaw)).max() < 0.5


@pytest.mark.slow
def test_policy_eval_save_scenes_then_scenes_replays_the_run(tmp_path, capsys):
    common = ["--policy", "grasp-only", "--max-pushes", "0", "--grasps-per-object", "0",
              "--no-progress"]
    first, second = tmp_path / "first.json", tmp_path / "second.json"
    assert cli(common + ["--objects", "3", "4", "--scenes-per-n", "1", "--save-scenes", str(first),
                         "--out", str(tmp_path / "a")]) == 0
    assert cli(common + ["--scenes", str(first), "--save-scenes", str(second),
                         "--out", str(tmp_path / "b")]) == 0
    assert "scenes of `" in capsys.readouterr().out
    a, b = load_scenes(first).scenes, load_scenes(second).scenes
    assert [s.name for s in a] == [s.name for s in b] == ["n3-scene0", "n4-scene0"]
    for sa, sb in zip(a, b):
        assert sb.source == sa.source and "scene seed" in sa.source
        assert [(o.kind, o.scale, o.color) for o in sa.objects] == \
            [(o.kind, o.scale, o.color) for o in sb.objects]
        assert np.abs(sa.poses()[:, :2] - sb.poses()[:, :2]).max() < 5e-4
    rows = [list(csv.DictReader(open(tmp_path / d / "episodes.csv"))) for d in ("a", "b")]
    assert [(r["n"], r["scene"], r["name"]) for r in rows[0]] == \
        [(r["n"], r["scene"], r["name"]) for r in rows[1]] == [("3", "0", "n3-scene0"),
                                                              ("4", "0", "n4-scene0")]
    assert rows[1][0]["seed"] == ""                            # from the file, not a seed
    written = json.loads((tmp_path / "b" / "config.json").read_text())
    assert written["config"]["scenes"] == str(first) and written["config"]["objects"] == [3, 4]
    assert written["scenes_sha256"] == hashlib.sha256(first.read_bytes()).hexdigest()


def test_policy_eval_refuses_bad_scene_files_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": FORMAT, "version": VERSION + 1, "scenes": []}))
    existing = tmp_path / "existing.json"
    existing.write_text("{}")
    cases = [(["--scenes", str(bad)], 1, f"version {VERSION + 1}"),
             (["--scenes", str(tmp_path / "absent.json")], 1, "no such file"),
             (["--scenes", str(SAMPLE), "--objects", "3", "3"], 2, "--objects choose seeded scenes"),
             (["--scenes", str(SAMPLE), "--scenes-per-n", "2"], 2, "--scenes-per-n choose seeded"),
             (["--save-scenes", str(existing)], 1, "exists; choose a new file name"),
             (["--save-scenes", str(tmp_path / "no" / "dir.json")], 1,
              "the folder of --save-scenes")]
    for argv, status, message in cases:
        assert cli(["--policy", "random", *argv, "--out", str(tmp_path / "x")]) == status, argv
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and err.startswith("policy-eval: error:")
        assert not (tmp_path / "x").exists()
    assert existing.read_text() == "{}"


def test_a_scene_that_fails_to_settle_stops_the_run_with_its_name():
    """play_episode turns reset_to's ValueError into a ScenesFileError naming file and scene."""
    from policy.evaluation.protocol import EvalConfig, play_episode

    class Env:
        sim = type("Sim", (), {"steps": 0})()
        catalogue = load_catalogue(None)

        def reset_to(self, spec, poses):
            raise ValueError("the scene is invalid (moving, overlapping or off the table)")

    scene = BenchmarkScene("tower", (SceneObject("tuna_can", (1, 1, 1), (0, 0, 0), (0.5, 0, 0)),))
    with pytest.raises(ScenesFileError, match=r"^hard\.json: scene 'tower': the scene is invalid"):
        play_episode(Env(), None, EvalConfig(scenes="hard.json"), 1, 0, scene)


def test_a_mesh_of_ones_own_enters_through_the_files_catalogue(tmp_path):
    """A kind from a manifest of user meshes (chid.catalogue.load_manifest), named relative to
    the scene file; policy-eval's config takes the file's catalogue; writing elsewhere keeps the
    manifest reachable."""
    import trimesh

    from policy.evaluation.protocol import EvalConfig, config_for_scenes

    (tmp_path / "meshes").mkdir()
    trimesh.creation.box((0.05, 0.04, 0.03)).export(tmp_path / "meshes" / "brick.obj")
    (tmp_path / "manifest.json").write_text(json.dumps({"objects": [
        {"name": "brick", "file": "meshes/brick.obj", "mass": 0.1, "friction": 0.5,
         "split": "test"}]}))
    doc = {"format": FORMAT, "version": VERSION, "catalogue": "manifest.json", "scenes": [
        {"name": "two-bricks", "objects": [
            {"kind": "brick", "scale": [1, 1, 1], "color": [0.7, 0.2, 0.1], "pose": [0.5, 0.0, 0.0]},
            {"kind": "brick", "scale": [1, 1, 1], "color": [0.7, 0.2, 0.1], "pose": [0.5, 0.045, 0.0]}]}]}
    (tmp_path / "scenes.json").write_text(json.dumps(doc))
    loaded = load_scenes(tmp_path / "scenes.json")
    assert loaded.catalogue == str((tmp_path / "manifest.json").resolve())
    config = config_for_scenes(EvalConfig(), "scenes.json", loaded)
    assert (config.env.catalogue, config.objects, config.scenes_per_n) == (loaded.catalogue, (2, 2), 1)
    (tmp_path / "elsewhere").mkdir()
    write_scenes(tmp_path / "elsewhere" / "copy.json", loaded.scenes, loaded.catalogue)
    copied = json.loads((tmp_path / "elsewhere" / "copy.json").read_text())
    assert copied["catalogue"] == "../manifest.json"
    assert load_scenes(tmp_path / "elsewhere" / "copy.json").scenes == loaded.scenes
    doc["scenes"][0]["objects"][1]["pose"] = [0.5, 0.03, 0.0]      # 1 cm into the first brick
    (tmp_path / "scenes.json").write_text(json.dumps(doc))
    # 10 mm of hull, and the two 1 mm collision margins PyBullet measures with
    with pytest.raises(ScenesFileError, match="objects 0 and 1 overlap by 12.0 mm as the simulator"):
        load_scenes(tmp_path / "scenes.json")


def play_pushes(env, pushes: int = 3) -> list[np.ndarray]:
    """The poses at the start and after each of up to ``pushes`` heuristic pushes."""
    from policy.agents.registry import make_policy
    from policy.task.actions import PUSH

    policy = make_policy("heuristic", env=env.config, workspace=env.sim.workspace)
    policy.reset(np.random.default_rng(0))
    poses = [env.sim.poses()]
    for _ in range(pushes):
        action = policy.select(env.observation, PUSH)
        if action is None or env.done:
            break
        env.step(action)
        poses.append(env.sim.poses())
    return poses


# (1, 3, 1) and (1, 4, 0): their replays drifted by a bit and then diverged while the file saved
# the poses read back after the start's respawn instead of the poses it was respawned at
@pytest.mark.parametrize("seed, n, scene", [(0, 5, 1), (1, 3, 1), (1, 4, 0)])
def test_a_saved_scene_replays_its_seeded_episode_bit_for_bit(env, tmp_path, seed, n, scene):
    """The canonical start: a seeded episode and the replay of its saved scene start from the
    same state, observe the same maps and push the objects to the same poses, bit for bit."""
    seeded = env.reset(seed, n, scene)
    saved = scene_from_sim(env.sim, env.spec, env.catalogue, f"n{n}-scene{scene}")
    assert all(o.rest is not None and len(o.rest) == 7 for o in saved.objects)
    seeded_poses = play_pushes(env)
    assert len(seeded_poses) > 1
    write_scenes(tmp_path / "s.json", [saved])
    loaded = load_scenes(tmp_path / "s.json").scenes[0]
    assert loaded.start_poses().shape == (n, 7)
    np.testing.assert_array_equal(loaded.start_poses(), [o.rest for o in saved.objects])  # JSON
    replayed = env.reset_to(loaded.spec(env.catalogue), loaded.start_poses())
    np.testing.assert_array_equal(env.sim.respawn_poses(), loaded.start_poses())
    np.testing.assert_array_equal(replayed.depth, seeded.depth)
    np.testing.assert_array_equal(replayed.color, seeded.color)
    assert replayed.score == seeded.score
    replayed_poses = play_pushes(env)
    assert len(replayed_poses) == len(seeded_poses)
    for a, b in zip(seeded_poses, replayed_poses):
        np.testing.assert_array_equal(b, a)


def test_a_saved_scene_without_its_rests_is_placed_by_pose_and_settles_again(env, tmp_path):
    seeded = env.reset(0, 5, 1)
    write_scenes(tmp_path / "s.json", [scene_from_sim(env.sim, env.spec, env.catalogue, "s")])
    loaded = load_scenes(tmp_path / "s.json").scenes[0]
    upright = [dataclasses.replace(o, rest=None) for o in loaded.objects]
    again = env.reset_to(loaded.spec(env.catalogue), np.array([o.pose for o in upright]))
    assert again.score == pytest.approx(seeded.score, abs=0.02)
