# ==============================================================================================
# sim_tasks: the benchmark
# ==============================================================================================
import json
import subprocess
import sys

import numpy as np
import pytest

import sim_tasks


def _sim_components(task):
    """(pick sub-instruction, (scene, receptacle)) per pick-and-place of a task."""
    subs = sim_tasks.subtask_instructions(task)
    return [(subs[2 * k], (task.scene, rec)) for k, (_, rec) in enumerate(task.steps)]


def test_sim_ood_tasks_recombine_seen_subtasks_only():
    train = [c for t in sim_tasks.all_tasks(sim_tasks.TRAIN_SUITES) for c in _sim_components(t)]
    picks, places = {p for p, _ in train}, {r for _, r in train}
    for task in sim_tasks.all_tasks(sim_tasks.OOD_SUITES):
        for pick, place in _sim_components(task):
            assert pick in picks, f"{task.id}: pick '{pick}' is never trained"
            assert place in places, f"{task.id}: place target {place} is never trained"
            assert (pick, place) not in train, f"{task.id}: combination seen in training"
    # and as in LIBERO, every trained pick goes to exactly one receptacle within a suite
    for suite in ("spatial", "goal", "object"):
        targets = {}
        for t in sim_tasks.TASKS[suite]:
            for pick, place in _sim_components(t):
                targets.setdefault(pick, set()).add(place)
        assert all(len(v) == 1 for v in targets.values())


def test_sim_observation_contract():
    env = sim_tasks.TaskEnv("goal/0", image_size=32)
    obs = env.reset(0)
    for key, (dtype, shape) in sim_tasks.observation_spec(32).items():
        assert obs[key].dtype == dtype and obs[key].shape == shape, key
    assert 0.0 <= obs["gripper"] <= sim_tasks.MAX_OPENING + 1e-3
    assert obs["third"].std() > 10 and obs["wrist"].std() > 10     # a real picture, not black
    obs2, success, done = env.step(np.zeros(7))
    assert not success and not done
    with pytest.raises(ValueError, match="7 finite"):
        env.step([0.0] * 6)


def test_sim_same_seed_same_episode():
    a = sim_tasks.run_expert(sim_tasks.TaskEnv("spatial/1", 32), seed=3)
    b = sim_tasks.run_expert(sim_tasks.TaskEnv("spatial/1", 32), seed=3)
    assert np.array_equal(a["third"][:5], b["third"][:5]) and np.array_equal(a["wrist"][:5], b["wrist"][:5])
    assert np.array_equal(a["actions"], b["actions"])
    c = sim_tasks.run_expert(sim_tasks.TaskEnv("spatial/1", 32), seed=4)
    assert not np.array_equal(a["third"][0], c["third"][0])


@pytest.mark.parametrize("suite", sim_tasks.SUITES)
def test_sim_expert_solves_every_suite(suite):
    for task in sim_tasks.TASKS[suite]:
        env = sim_tasks.TaskEnv(task, 32)
        ep = sim_tasks.run_expert(env, seed=7)
        assert ep["meta"]["success"], task.id
        assert not env.warnings(), env.warnings()
        # ground truth: phases in order, 2 sub-tasks per pick-and-place, gripper polarity
        assert ep["subtask"][0] == 0 and ep["subtask"][-1] == 2 * len(task.steps) - 1
        assert np.all(np.diff(ep["subtask"]) >= 0)
        closed = ep["actions"][:, 6] == sim_tasks.GRIPPER_CLOSE
        grasp = ep["phase"] == sim_tasks.PHASES.index("grasp")
        assert closed[grasp].all() and not closed[ep["phase"] == sim_tasks.PHASES.index("approach")].any()


def test_sim_random_actions_raise_no_mujoco_warning():
    rng = np.random.default_rng(0)
    for scene_task in ("spatial/0", "goal/0", "object/0", "long/0"):
        env = sim_tasks.TaskEnv(scene_task, 16)
        env.reset(1)
        for _ in range(150):
            a = np.concatenate([rng.uniform(-1, 1, 3) * sim_tasks.MAX_DPOS,
                                rng.uniform(-1, 1, 3) * sim_tasks.MAX_DROT, [rng.choice([-1.0, 1.0])]])
            env.step(a)
        assert not env.warnings(), (scene_task, env.warnings())
        assert np.all(np.isfinite(env.data.qpos))


def test_sim_grasp_holds_during_transport():
    env = sim_tasks.TaskEnv("goal/2", 16)           # the tall block, the hardest to hold
    ep = sim_tasks.run_expert(env, seed=11)
    transport = ep["phase"] == sim_tasks.PHASES.index("transport")
    opening = ep["gripper"][transport]
    assert opening.min() > 0.03                      # fingers stay on the 38 mm block, never close through


def test_sim_demo_round_trip_and_bad_files(tmp_path):
    entries = sim_tasks.generate_demos(tmp_path, ("object",), episodes=1, image_size=16, log=lambda *_: None)
    assert len(entries) == 3
    eps = sim_tasks.load_demo_dir(tmp_path)
    ref = sim_tasks.run_expert(sim_tasks.TaskEnv("object/0", 16), entries[0]["seed"])
    for key in sim_tasks.DEMO_KEYS:
        assert np.array_equal(eps[0][key], ref[key].astype(sim_tasks.DEMO_KEYS[key])), key
    assert eps[0]["meta"]["subtasks"] == ["pick up the yellow cube", "place the yellow cube in the basket"]
    # truncated file
    path = tmp_path / entries[1]["file"]
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(sim_tasks.DemoFileError, match="corrupted or truncated"):
        sim_tasks.load_demo(path)
    with pytest.raises(sim_tasks.DemoFileError, match="no index.json"):
        sim_tasks.load_demo_dir(tmp_path / "nowhere")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(sim_tasks.DemoFileError, match="junk.npz"):
        sim_tasks.load_demo(tmp_path / "junk.npz")


def test_sim_bad_names_and_sizes_give_clear_errors():
    with pytest.raises(ValueError, match="choose from spatial, goal"):
        sim_tasks.get_task("kitchen/0")
    with pytest.raises(ValueError, match=r"goal/0 \.\. goal/2"):
        sim_tasks.get_task("goal/9")
    with pytest.raises(ValueError, match="image size"):
        sim_tasks.TaskEnv("goal/0", image_size=3)
    with pytest.raises(ValueError, match="unknown suite 'nope'"):
        sim_tasks.parse_suites("goal,nope")
    r = subprocess.run([sys.executable, "sim_tasks.py", "render", "--task", "goal/7"], capture_output=True, text=True)
    assert r.returncode == 2 and "error: unknown task" in r.stderr and "Traceback" not in r.stderr


def test_sim_cli_list_json():
    r = subprocess.run([sys.executable, "sim_tasks.py", "list", "--json"], capture_output=True, text=True, check=True)
    table = json.loads(r.stdout)
    assert set(table) == set(sim_tasks.SUITES)
    assert table["long"][0]["subtasks"][2].startswith("pick up")
