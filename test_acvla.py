"""Tests of the AC-VLA reference implementation: simulator, data, model, training, PIPER shim.

    python -m pytest -q test_acvla.py               # the whole suite, a few minutes on 2 CPU cores
    python -m pytest -q test_acvla.py -k piper      # one part: sim / data / model / train / piper
"""
import contextlib
import doctest
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import types
import warnings
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
import torch

import acvla
import piper
import sim_tasks
from acvla import PAD_ID, UNK_ID, PolicyConfig, Tokenizer, VLAPolicy, attend, sample_tau
from experiments import align_score
from experiments.align_score import boundary_errors
from experiments.bench import random_model_batch


def _noise(cfg, B: int, seed: int) -> torch.Tensor:
    """The flow's starting point x_0 (B, H, D), seeded."""
    return torch.randn(B, cfg.horizon, cfg.action_dim, generator=torch.Generator().manual_seed(seed))


# ==============================================================================================
# sim_tasks: the benchmark (task table, expert, observations, demo files)
# ==============================================================================================
def _sim_components(task):
    """(pick sub-instruction, (scene, receptacle)) per pick-and-place of a task."""
    subs = sim_tasks.subtask_instructions(task)
    return [(subs[2 * k], (task.scene, rec)) for k, (_, rec) in enumerate(task.steps)]


def test_sim_splits_are_honest():
    for scene, split in sim_tasks.SPLITS.items():
        items = sim_tasks.SCENES[scene]
        starts = {it.name for it in items if it.kind == "object"}
        recs = {it.name for it in items if it.kind == "receptacle"}
        parts = [*split.values(), sim_tasks.HELD_OUT[scene]]
        pairs = [p for part in parts for p in part]
        assert len(starts) >= 4 and len(recs) >= 4
        assert sorted(pairs) == sorted((s, r) for s in starts for r in recs), scene  # each once
        assert len(sim_tasks.HELD_OUT[scene]) >= 2
        train = split["train"]
        assert {s for s, _ in train} == starts and {r for _, r in train} == recs
        assert all(sum(r == rec for _, r in train) == 2 for rec in recs)   # each from two starts
        assert all(sum(s == start for s, _ in train) == 2 for start in starts)   # each to two
    train = [c for t in sim_tasks.all_tasks(sim_tasks.TRAIN_SUITES) for c in _sim_components(t)]
    picks, places = {p for p, _ in train}, {r for _, r in train}
    for task in sim_tasks.all_tasks(sim_tasks.VAL_SUITES + sim_tasks.OOD_SUITES):
        for pick, place in _sim_components(task):
            assert pick in picks, f"{task.id}: pick '{pick}' is never trained"
            assert place in places, f"{task.id}: place target {place} is never trained"
            assert (pick, place) not in train, f"{task.id}: combination seen in training"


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


def test_sim_episode_seeds_differ_per_suite_and_seed():
    seeds = [s for t in sim_tasks.all_tasks() for e in (0, 1)
             for s in sim_tasks.eval_episode_seeds(t, 20, e)]
    assert len(set(seeds)) == len(seeds) and min(seeds) >= 10_000_000   # never a demo seed
    first = {t.id: sim_tasks.eval_episode_seeds(t, 1)[0] for t in sim_tasks.all_tasks()}
    assert len({first["spatial/0"], first["spatial_val/0"], first["spatial_ood/0"]}) == 3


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


def test_sim_outcome_names_what_went_wrong():
    env = sim_tasks.TaskEnv("goal_ood/0", 16)       # red cube -> tray
    env.reset(3)
    assert env.outcome() == ("no grasp", 0)
    assert sim_tasks.run_expert(env, seed=3, record=False)["meta"]["success"]
    assert env.outcome() == ("success", 1)
    # the same final scene, judged as other tasks of the goal scene
    env.task = sim_tasks.get_task("goal/0")          # red cube -> bowl: it is in the tray
    assert env.outcome() == ("wrong receptacle", 0)
    env.task = sim_tasks.get_task("goal/1")          # blue cylinder: never lifted, the cube was
    assert env.outcome() == ("wrong object", 0)
    long_env = sim_tasks.TaskEnv("long/0", 16)
    assert sim_tasks.run_expert(long_env, seed=3, record=False)["meta"]["success"]
    assert long_env.outcome() == ("success", 2)


def test_sim_dart_noise_moves_the_hand_not_the_labels(tmp_path):
    env = sim_tasks.TaskEnv("goal/0", 16)
    clean = sim_tasks.run_expert(env, seed=5, record=True)
    noisy = sim_tasks.run_expert(env, seed=5, record=True, action_noise=0.006)
    again = sim_tasks.run_expert(env, seed=5, record=True, action_noise=0.006)
    assert noisy["meta"]["success"] and noisy["meta"]["action_noise"] == 0.006
    assert np.array_equal(noisy["actions"], again["actions"])          # same seed, same demo
    # the executed path leaves the recorded actions' path: the labels are the expert's reaction
    moved = np.diff(noisy["ee_pose"][:, :3], axis=0)
    gap = np.abs(moved - np.clip(noisy["actions"][:-1, :3], -sim_tasks.MAX_DPOS, sim_tasks.MAX_DPOS))
    assert gap.max() > 0.004 and len(noisy["actions"]) != len(clean["actions"])
    # ... but not while the fingers close: grasps stay exact
    grasp = noisy["phase"][:-1] == sim_tasks.PHASES.index("grasp")
    assert np.abs(moved[grasp]).max() < 0.002
    sim_tasks.generate_demos(tmp_path, ("goal",), episodes=1, image_size=16, action_noise=0.0,
                             log=lambda *_: None)
    with pytest.raises(sim_tasks.DemoFileError, match="action noise, arrival kick"):
        sim_tasks.generate_demos(tmp_path, ("goal",), episodes=1, image_size=16, log=lambda *_: None)


def test_sim_arrival_kick_pushes_the_hand_and_the_labels_point_back(tmp_path):
    env = sim_tasks.TaskEnv("spatial/1", 16)          # front cube -> bowl
    pushed = 0
    for seed in range(8):
        plain = sim_tasks.run_expert(env, seed, record=False, action_noise=0.0)
        ep = sim_tasks.run_expert(env, seed, action_noise=0.0, arrival_kick=0.1)
        assert ep["meta"]["success"] and ep["meta"]["arrival_kick"] == 0.1
        if len(ep["actions"]) == len(plain["actions"]):
            continue                                  # this place was not pushed
        pushed += 1
        moved = np.diff(ep["ee_pose"][:, :2], axis=0)  # executed, against the labels
        push = np.flatnonzero(np.abs(moved - ep["actions"][:-1, :2]).max(1) > 0.01)
        assert 0 < len(push) <= sim_tasks.ARRIVAL_STEPS
        to_bowl = env.receptacle_pos("bowl")[:2] - ep["ee_pose"][push, :2]
        assert (np.sum(ep["actions"][push, :2] * to_bowl, axis=1) > 0).all()
    assert 0 < pushed < 8                             # about half the places
    with pytest.raises(ValueError, match="arrival kick"):
        sim_tasks.generate_demos(tmp_path, arrival_kick=0.01)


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
    ref = sim_tasks.run_expert(sim_tasks.TaskEnv("object/0", 16), entries[0]["seed"],
                               action_noise=sim_tasks.DEMO_ACTION_NOISE,
                               arrival_kick=sim_tasks.DEMO_ARRIVAL_KICK)
    for key in sim_tasks.DEMO_KEYS:
        assert np.array_equal(eps[0][key], ref[key].astype(sim_tasks.DEMO_KEYS[key])), key
    assert eps[0]["meta"]["subtasks"] == ["pick up the yellow cube", "place it in the basket"]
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
    with pytest.raises(ValueError, match=r"goal/0 \.\. goal/9"):
        sim_tasks.get_task("goal/10")
    with pytest.raises(ValueError, match="image size"):
        sim_tasks.TaskEnv("goal/0", image_size=3)
    with pytest.raises(ValueError, match="unknown suite 'nope'"):
        sim_tasks.parse_suites("goal,nope")
    r = subprocess.run([sys.executable, "sim_tasks.py", "render", "--task", "goal/10"], capture_output=True, text=True)
    assert r.returncode == 2 and "error: unknown task" in r.stderr and "Traceback" not in r.stderr


def test_sim_env_pool_threads_change_nothing():
    runs = []
    for threaded in (True, False):
        pool = sim_tasks.EnvPool("goal/0", 3, 32, threaded=threaded)
        obs = pool.run([lambda env, s=s: env.reset(s) for s in (4, 5, 6)])
        steps = pool.run([lambda env: env.step(np.r_[0.01, 0, -0.01, 0, 0, 0, 1])] * 2, [2, 0])
        runs.append((obs, steps, pool.run([lambda env: env.outcome()] * 3)))
        pool.close()
    (o1, s1, r1), (o2, s2, r2) = runs
    assert all(np.array_equal(a["third"], b["third"]) for a, b in zip(o1, o2)) and r1 == r2
    assert all(np.array_equal(a[0]["wrist"], b[0]["wrist"]) and a[1:] == b[1:]
               for a, b in zip(s1, s2))
    pool = sim_tasks.EnvPool("goal/0", 1, 32)
    with pytest.raises(ValueError, match="7 finite numbers"):        # raised in the caller
        pool.run([lambda env: env.step([0.0])])
    pool.close()


def test_sim_cli_list_json():
    r = subprocess.run([sys.executable, "sim_tasks.py", "list", "--json"], capture_output=True, text=True, check=True)
    table = json.loads(r.stdout)
    assert set(table) == set(sim_tasks.SUITES)
    assert table["long"][0]["subtasks"][2].startswith("pick up")


# ==============================================================================================
# acvla data: decomposer, aligner, datasets, mixed sampler
# ==============================================================================================
_DATA_ROOT = Path(__file__).resolve().parent


# ---- synthetic trajectories --------------------------------------------------------------------

def _data_piecewise_demo(moving, closed_cmd, T=60, v=0.01, image_size=4):
    """A demo moving v m/step along x on the steps in `moving`, still elsewhere; gripper command
    +1 on the steps in closed_cmd, -1 elsewhere. speed[t] = v exactly where t is moving."""
    speed = np.zeros(T)
    speed[list(moving)] = v
    speed[-1] = 0.0
    x = np.r_[0.0, np.cumsum(speed[:-1])]
    pose = np.zeros((T, 6), np.float32)
    pose[:, 0] = x
    pose[:, 3] = np.pi                                   # gripper pointing down
    cmd = np.full(T, -1.0, np.float32)
    cmd[list(closed_cmd)] = 1.0
    actions = np.zeros((T, 7), np.float32)
    actions[:-1, 0] = np.diff(x)
    actions[:, 6] = cmd
    opening = np.where(cmd > 0, 0.04, 0.07).astype(np.float32)
    img = np.zeros((T, image_size, image_size, 3), np.uint8)
    img[:, 0, 0, 0] = np.arange(T) % 256                 # tag each image with its step
    return {"third": img, "wrist": img.copy(), "ee_pose": pose, "gripper": opening,
            "actions": actions, "phase": np.zeros(T, np.int8), "subtask": np.zeros(T, np.int8),
            "meta": {"instruction": "pick up the red cube and place it on the plate"}}


# moving on 0-9, 18-24, 32-34, 41-58; pauses 10-17 (grasp), 25-31 (no gripper), 35-40 (release)
_DATA_MOVING = [*range(0, 10), *range(18, 25), *range(32, 35), *range(41, 59)]
_DATA_CLOSED = range(10, 35)


def _data_expert_episode(pairs, rng, image_size=8, hold_grasp=7, hold_place=6, noise=5e-5):
    """An expert like the simulator's: P-controlled moves (<= 2 cm/step, slowing near targets),
    a still hold while the fingers close / open, ground-truth phase and sub-task labels.

    pairs: [(object name, object xyz, target name, target xyz)], one pick-and-place each.
    Sub-task 2k = pick k (includes the previous retreat), 2k+1 = place k; the last runs to the end.
    """
    pos = np.array([0.0, 0.0, 0.30])
    opening, rec = 0.07, {k: [] for k in ("pose", "act", "open", "phase", "sub")}

    def step(delta, cmd, phase, sub):
        nonlocal pos, opening
        opening += np.clip((0.04 if cmd > 0 else 0.07) - opening, -0.012, 0.012)
        rec["pose"].append(np.r_[pos + rng.normal(0, noise, 3), np.pi, 0.0, 0.0])
        rec["act"].append(np.r_[delta, 0, 0, 0, cmd])
        rec["open"].append(opening)
        rec["phase"].append(phase)
        rec["sub"].append(sub)
        pos = pos + delta

    def move(goal, cmd, phase, sub):
        while np.linalg.norm(goal - pos) > 0.002:
            d = goal - pos
            step(d / np.linalg.norm(d) * min(0.02, 0.35 * np.linalg.norm(d)), cmd, phase, sub)

    for k, (_, obj, _, target) in enumerate(pairs):
        obj, target = np.asarray(obj, float), np.asarray(target, float)
        move(obj + [0, 0, 0.10], -1, 0, 2 * k)           # approach: above, then down
        move(obj, -1, 0, 2 * k)
        for _ in range(hold_grasp):                      # grasp: fingers close, hand still
            step(np.zeros(3), 1, 1, 2 * k)
        move(obj + [0, 0, 0.10], 1, 2, 2 * k + 1)        # transport: lift, over, down
        move(target + [0, 0, 0.12], 1, 2, 2 * k + 1)
        move(target + [0, 0, 0.03], 1, 2, 2 * k + 1)
        for _ in range(hold_place):                      # place: fingers open, hand still
            step(np.zeros(3), -1, 3, 2 * k + 1)
        nxt = 2 * k + 2 if k + 1 < len(pairs) else 2 * k + 1
        move(target + [0, 0, 0.15], -1, 4, nxt)          # retreat: lift
    T = len(rec["act"])
    names = [(o, t) for o, _, t, _ in pairs]
    if len(pairs) == 1:
        instruction = f"pick up the {names[0][0]} and place it on the {names[0][1]}"
        subtasks = [f"pick up the {names[0][0]}", f"place it on the {names[0][1]}"]
    else:
        instruction = f"put both the {names[0][0]} and the {names[1][0]} in the {names[0][1]}"
        subtasks = [s for o, t in names for s in (f"pick up the {o}", f"place it in the {t}")]
    return {"third": rng.integers(0, 256, (T, image_size, image_size, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (T, image_size, image_size, 3), dtype=np.uint8),
            "ee_pose": np.array(rec["pose"], np.float32), "gripper": np.array(rec["open"],
                                                                               np.float32),
            "actions": np.array(rec["act"], np.float32), "phase": np.array(rec["phase"], np.int8),
            "subtask": np.array(rec["sub"], np.int8),
            "meta": {"instruction": instruction, "task": "synthetic", "suite": "synthetic",
                     "seed": 0, "image_size": image_size, "subtasks": subtasks,
                     "phases": ["approach", "grasp", "transport", "place", "retreat"],
                     "success": True}}


def _data_expert_demos(n=4, seed=0):
    rng = np.random.default_rng(seed)
    demos = []
    for i in range(n):
        cube = [rng.uniform(0.3, 0.5), rng.uniform(-0.2, 0.0), 0.02]
        plate = [rng.uniform(0.3, 0.5), rng.uniform(0.1, 0.3), 0.01]
        if i % 2 == 0:
            demos.append(_data_expert_episode([("red cube", cube, "plate", plate)], rng))
        else:
            cyl = [rng.uniform(0.2, 0.3), rng.uniform(-0.3, -0.1), 0.03]
            demos.append(_data_expert_episode([("red cube", cube, "tray", plate),
                                               ("blue cylinder", cyl, "tray", plate)], rng))
    return demos


# ---- aligner -----------------------------------------------------------------------------------

def test_data_displacement_is_eq2_by_hand():
    pose = np.zeros((5, 6))
    pose[:, 0] = [0.0, 0.01, 0.03, 0.06, 0.06]           # steps of 1, 2, 3, 0 cm
    speed = acvla.step_displacement(pose)
    np.testing.assert_allclose(speed, [0.01, 0.02, 0.03, 0.0, 0.0], atol=1e-12)
    # H = 3: D(A_t) = (|p_{t+1}-p_t| + |p_{t+2}-p_{t+1}|) / 3, zero motion past the end
    np.testing.assert_allclose(acvla.chunk_displacement(speed, 3),
                               [0.03 / 3, 0.05 / 3, 0.03 / 3, 0.0, 0.0], atol=1e-12)
    rot = np.zeros((2, 6))
    rot[:, 3] = [3.13, -3.13]                             # an rpy wrap-around is no motion
    assert acvla.step_displacement(rot)[0] == 0.0


def test_data_aligner_cuts_at_exact_steps():
    demo = _data_piecewise_demo(_DATA_MOVING, _DATA_CLOSED)
    cfg = acvla.AlignConfig(disp_horizon=6, eps=1e-3)
    al = acvla.align_demo(demo, ["pick up the red cube", "place the red cube on the plate"],
                          1e-3, cfg)
    # grasp run: transition at 10 + still chunks 10..13; motion resumes at 18
    # pause run 25..27 (chunks inside 25..31) -> 32; release: transition 35, chunks 35..36 -> 41;
    # the still last chunk (t = 59) touches the end and is no cut
    assert al.cuts == [acvla.Cut(18, "close", (10, 13)), acvla.Cut(32, "still", (25, 27)),
                       acvla.Cut(41, "open", (35, 36))]
    assert al.ok, al.reason
    assert [(s.start, s.end, s.phase) for s in al.segments] == [(0, 18, "pick"), (18, 60, "place")]
    names = np.array(acvla.STEP_PHASES)[al.phase]
    assert set(names[:18]) == {"pick"} and set(names[18:35]) == {"place"}
    assert set(names[35:]) == {"release"}
    # the timeline drawn in acvla.py's aligner comment: the same without the 25-31 pause
    plain = _data_piecewise_demo([*range(0, 10), *range(18, 35), *range(41, 59)], _DATA_CLOSED)
    drawn = acvla.align_demo(plain, ["pick up the cube", "place the cube on the plate"], 1e-3, cfg)
    assert [(c.step, c.run) for c in drawn.cuts] == [(18, (10, 13)), (41, (35, 36))]
    assert "".join("pPro"[p] for p in drawn.phase) == "p" * 18 + "P" * 17 + "r" * 25
    # a third sub-task of another kind ends the place at the release cut and runs to the end
    al3 = acvla.align_demo(demo, ["pick up the red cube", "place the red cube in the drawer",
                                  "close the drawer"], 1e-3, cfg)
    assert [(s.start, s.end, s.phase) for s in al3.segments] == [
        (0, 18, "pick"), (18, 41, "place"), (41, 60, "other")]


def test_data_other_subtasks_take_the_longest_pause_before_the_grasp():
    cuts = [acvla.Cut(6, "still", (2, 3)), acvla.Cut(14, "still", (8, 12)),
            acvla.Cut(30, "close", (22, 26)), acvla.Cut(50, "open", (44, 46))]
    subs = ["turn on the stove", "pick up the moka pot", "place the moka pot on the stove"]
    segs, reason = acvla.align_subtasks(subs, cuts, 70)
    assert reason == ""
    assert [(s.start, s.end, s.phase) for s in segs] == [(0, 14, "other"), (14, 30, "pick"),
                                                         (30, 70, "place")]
    segs, reason = acvla.align_subtasks(subs, cuts[2:], 70)   # no pause before the grasp
    assert segs == [] and "need 1 pause" in reason


def test_data_debounce_removes_flicker():
    x = np.array([0, 0, 0, 1, 0, 0, 0, 1, 1, 1, 1], bool)
    assert acvla.debounce(x, 3).astype(int).tolist() == [0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1]
    assert acvla.debounce(x, 1).tolist() == x.tolist()              # min_run 1 = off
    assert acvla.debounce(np.array([1, 0, 0, 0, 0], bool), 3).tolist() == [False] * 5
    assert acvla.debounce(np.array([1, 1], bool), 3).tolist() == [True, True]  # only run kept
    # a one-step close command during the retreat is not a sub-task boundary
    demo = _data_piecewise_demo(_DATA_MOVING, [*_DATA_CLOSED, 50])
    subs = ["pick up the red cube", "place the red cube on the plate"]
    al = acvla.align_demo(demo, subs, 1e-3, acvla.AlignConfig(eps=1e-3))
    assert al.ok and [s.start for s in al.segments] == [0, 18]
    raw = acvla.align_demo(demo, subs, 1e-3, acvla.AlignConfig(eps=1e-3, min_run=1))
    assert not raw.ok and "do not match" in raw.reason


def test_data_binarise_gripper_thresholds():
    cmd = np.array([-1.0, -1.0, 1.0, 1.0, -1.0])
    assert acvla.binarise_gripper(cmd, 0.0, True).tolist() == [False, False, True, True, False]
    opening = np.array([0.07, 0.065, 0.05, 0.04, 0.07])              # metres
    assert acvla.binarise_gripper(opening, 0.06, False).tolist() == [False, False, True, True,
                                                                     False]


def test_data_eps_two_means_on_bimodal_log_d():
    rng = np.random.default_rng(0)
    still = np.exp(rng.normal(np.log(2e-4), 0.3, 400))
    moving = np.exp(rng.normal(np.log(1.5e-2), 0.3, 900))
    fit = acvla.fit_eps([still, moving], d_floor=1e-5)
    assert 1e-3 < fit.eps < 4e-3                          # ~ exp(mean of the two log centres)
    assert fit.n_still == 400 and fit.n_moving == 900
    assert fit.still == pytest.approx(2e-4, rel=0.1) and fit.moving == pytest.approx(1.5e-2,
                                                                                     rel=0.1)
    assert fit.separation > 0.9 and "two-means" in str(fit)
    assert acvla.fit_eps([still, moving, [np.nan, np.inf]], d_floor=1e-5) == fit   # ignored
    thr, lo, hi, n_lo, _ = acvla.two_means_1d([0.0, 1.0, 1.0, 9.0, 10.0])
    assert (n_lo, lo, hi, thr) == (3, 2 / 3, 9.5, (2 / 3 + 9.5) / 2)   # checked by hand
    with pytest.raises(ValueError, match="no pause and motion"):
        acvla.fit_eps([np.full(50, 0.01)])
    with pytest.raises(ValueError, match="pass --eps"):
        acvla.fit_eps([])


def test_data_count_mismatch_is_left_out_and_counted():
    # a regrasp: close, open, close, open for an instruction with one pick and one place
    closed = [*range(10, 20), *range(26, 35)]
    demo = _data_piecewise_demo(range(59), closed)
    subs = ["pick up the red cube", "place the red cube on the plate"]
    al = acvla.align_demo(demo, subs, 1e-3, acvla.AlignConfig(eps=1e-3))
    assert not al.ok and al.segments == [] and al.phase is None
    assert "[close, open, close, open]" in al.reason and "[pick, place]" in al.reason
    good = _data_piecewise_demo(_DATA_MOVING, _DATA_CLOSED)
    als = [acvla.align_demo(d, subs, 1e-3, acvla.AlignConfig(eps=1e-3)) for d in (good, demo)]
    ds = acvla.build_dataset([good, demo], als, horizon=4)
    assert ds.left_out == [(1, al.reason)] and ds.dropped == []
    assert len(ds.full_ids) == 120 and len(ds.sub_ids) == 60   # left out: full samples only
    # the wrist mask of a left-out demo falls back to the gripper command (closed)
    second = ds.samples[ds.full_ids][60:]
    assert second[:, acvla.SAMPLE_MASK].tolist() == [int(t in closed) for t in range(60)]


def test_data_bad_demos_get_a_reason_never_lost():
    subs = ["pick up the red cube", "place it on the plate"]
    cfg = acvla.AlignConfig(eps=1e-3)
    nan = _data_piecewise_demo(_DATA_MOVING, _DATA_CLOSED)
    nan["ee_pose"][7, 1] = np.nan
    short = {k: (v[:4] if isinstance(v, np.ndarray) else v)
             for k, v in _data_piecewise_demo(_DATA_MOVING, _DATA_CLOSED).items()}
    still = _data_piecewise_demo(_DATA_MOVING, [])                 # no gripper transition
    noinstr = _data_piecewise_demo(_DATA_MOVING, _DATA_CLOSED)
    noinstr["meta"] = {"instruction": "  "}
    demos = [nan, short, still, noinstr]
    per_demo = acvla.decompose_demos(demos, acvla.RuleDecomposer())
    assert per_demo[3] is None and per_demo[0] == subs
    als = [acvla.align_demo(d, s, 1e-3, cfg) for d, s in zip(demos, per_demo)]
    assert "NaN/inf in ee_pose at 1 step(s), first 7" in als[0].reason
    assert als[1].reason == "too short: 4 steps < H = 6"
    assert "gripper events [none]" in als[2].reason
    assert als[3].reason == "no usable instruction"
    ds = acvla.build_dataset(demos, als, horizon=8)
    assert [i for i, _ in ds.dropped] == [0, 3] and [i for i, _ in ds.left_out] == [1, 2]
    assert len(ds.full_ids) == 4 + 60 and len(ds.sub_ids) == 0    # short demo: padded chunks
    with pytest.raises(ValueError, match="non-empty string"):
        acvla.RuleDecomposer().decompose("   ")
    with pytest.raises(ValueError, match="non-empty string"):
        acvla.RuleDecomposer().decompose(None)


def test_data_expert_demos_boundaries_within_two_steps():
    demos = _data_expert_demos(4)
    subs = acvla.decompose_demos(demos, acvla.RuleDecomposer())
    assert subs == [d["meta"]["subtasks"] for d in demos]          # rules = simulator strings
    als, fit = acvla.align_demos(demos, subs, acvla.AlignConfig())
    assert 2e-4 < fit.eps < 5e-3 and fit.separation > 0.7, fit
    for d, al in zip(demos, als):
        assert al.ok, al.reason
        err = boundary_errors(al.segments, d["subtask"])
        assert err is not None and err.max() <= 2, err
        holding = al.phase == acvla.PHASE_PLACE
        assert holding.sum() >= 0.9 * (d["phase"] == 2).sum()    # masked ~ ground-truth transport
        assert not holding[d["phase"] == 0].any()                 # never while approaching
    # the measured finger opening gives the same cuts within +-2 steps
    als_o, _ = acvla.align_demos(demos, subs, acvla.AlignConfig(gripper="opening"))
    for d, al in zip(demos, als_o):
        err = boundary_errors(al.segments, d["subtask"])
        assert al.ok and err.max() <= 2, (al.reason, err)


# ---- decomposer --------------------------------------------------------------------------------

_DATA_RULE_TABLE = [
    ("pick up the red cube and place it on the plate",
     ["pick up the red cube", "place it on the plate"]),
    ("put the red cube on the plate", ["pick up the red cube", "place it on the plate"]),
    ("pick up the red cube on the shelf and place it in the bowl",
     ["pick up the red cube on the shelf", "place it in the bowl"]),
    ("put both the red cube and the blue cylinder in the tray",
     ["pick up the red cube", "place it in the tray", "pick up the blue cylinder",
      "place it in the tray"]),
    ("pick up the black bowl between the plate and the ramekin and place it on the plate",
     ["pick up the black bowl between the plate and the ramekin",
      "place it on the plate"]),
    ("put the black bowl between the plate and the ramekin on the plate",
     ["pick up the black bowl between the plate and the ramekin",
      "place it on the plate"]),
    ("pick up the black bowl next to the cookie box and place it on the plate",
     ["pick up the black bowl next to the cookie box", "place it on the plate"]),
    ("pick up the alphabet soup and place it in the basket",
     ["pick up the alphabet soup", "place it in the basket"]),
    ("Pick up the ketchup, then put it in the basket.",
     ["pick up the ketchup", "place it in the basket"]),
    ("put the wine bottle on top of the cabinet",
     ["pick up the wine bottle", "place it on top of the cabinet"]),
    ("open the middle drawer of the cabinet", ["open the middle drawer of the cabinet"]),
    ("turn on the stove", ["turn on the stove"]),
    ("push the plate to the front of the stove", ["push the plate to the front of the stove"]),
    ("open the top drawer and put the bowl inside",
     ["open the top drawer", "pick up the bowl", "place it inside the top drawer"]),
    ("turn on the stove and put the moka pot on it",
     ["turn on the stove", "pick up the moka pot", "place it on the stove"]),
    ("put the black bowl in the bottom drawer of the cabinet and close it",
     ["pick up the black bowl", "place it in the bottom drawer of the cabinet",
      "close the bottom drawer of the cabinet"]),
    ("put the white mug on the left plate and put the yellow and white mug on the right plate",
     ["pick up the white mug", "place it on the left plate",
      "pick up the yellow and white mug", "place it on the right plate"]),
    ("put the white mug on the plate and put the chocolate pudding to the right of the plate",
     ["pick up the white mug", "place it on the plate", "pick up the chocolate pudding",
      "place it to the right of the plate"]),
    ("put both moka pots on the stove",
     ["pick up the first moka pot", "place it on the stove",
      "pick up the second moka pot", "place it on the stove"]),
    ("stack the black bowl at the front on the black bowl in the middle",
     ["pick up the black bowl at the front",
      "place it on the black bowl in the middle"]),
    ("put the red cube in the bowl put the blue cylinder on the plate",     # run-on sentences
     ["pick up the red cube", "place it in the bowl", "pick up the blue cylinder",
      "place it on the plate"]),
    ("pick up the plate and place it in the tray pick up the blue cylinder and place it in "
     "the bowl", ["pick up the plate", "place it in the tray", "pick up the blue cylinder",
                  "place it in the bowl"]),
]


@pytest.mark.parametrize("instruction,expected", _DATA_RULE_TABLE)
def test_data_rule_decomposer_table(instruction, expected):
    with warnings.catch_warnings():
        warnings.simplefilter("error")                  # a parsed instruction never warns
        assert acvla.RuleDecomposer().decompose(instruction) == expected


def test_data_rule_decomposer_unparseable_comes_back_whole():
    for text in ["tidy up the table", "stack the left bowl on the right bowl and place them in "
                 "the tray", "put the cube"]:
        with pytest.warns(acvla.DecomposeWarning, match="keeping it as one sub-task"):
            assert acvla.RuleDecomposer().decompose(f"  {text} ") == [text]


def test_data_few_shot_answers_are_the_rules_answers():
    for question, answer in acvla.LLM_FEW_SHOT:
        assert acvla.RuleDecomposer().decompose(question) == answer
    msgs = acvla.llm_messages("put the red cube on the plate")
    assert msgs[0]["role"] == "system" and msgs[-1] == {"role": "user",
                                                        "content": "put the red cube on the plate"}
    assert len(msgs) == 2 + 2 * len(acvla.LLM_FEW_SHOT)


def test_data_docstring_examples_run():
    import doctest
    result = doctest.testmod(acvla)
    assert result.attempted >= 1 and result.failed == 0


def test_data_parse_llm_reply_is_strict():
    instr = "pick up the red cube and place it on the plate"
    good = '```json\n["Pick up the red cube.", "place the red cube on the plate"]\n```'
    assert acvla.parse_llm_reply(good, instr) == ["pick up the red cube",
                                                  "place the red cube on the plate"]
    for bad, why in [("Sure! First pick up the cube.", "not JSON"), ('{"a": 1}', "not an array"),
                     ("[]", "0 sub-tasks"), (json.dumps(["x"] * 9), "9 sub-tasks"),
                     ('["pick up the red cube", ""]', "empty"),
                     ('["wave hello to the user"]', "mentions nothing")]:
        with pytest.raises(ValueError, match=why):
            acvla.parse_llm_reply(bad, instr)


class _DataLLMServer:
    """A chat-completions server on 127.0.0.1; .mode picks the reply, .requests counts calls."""

    def __init__(self):
        self.mode, self.requests, self.bodies = "good", 0, []
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def do_POST(self):
                owner.requests += 1
                size = int(self.headers["Content-Length"])
                owner.bodies.append(json.loads(self.rfile.read(size)))
                if owner.mode == "timeout":
                    time.sleep(1.0)
                if owner.mode == "500":
                    self.send_error(500, "boom")
                    return
                content = {"good": '["pick up the red cube", "place it on the plate"]',
                           "prose": "You should first pick up the red cube, then place it.",
                           "malformed": '["pick up the red cube", "place the',
                           "timeout": "[]"}[owner.mode]
                body = json.dumps({"choices": [{"message": {"role": "assistant",
                                                            "content": content}}]}).encode()
                try:
                    self.send_response(200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                except OSError:                  # the client gave up (timeout test)
                    pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


def test_data_llm_decomposer_against_a_real_http_server(tmp_path):
    server = _DataLLMServer()
    try:
        cfg = acvla.LLMConfig(url=server.url, model="tiny-test", api_key="k", timeout_s=0.5)
        llm = acvla.LLMDecomposer(cfg)
        cache = acvla.CachedDecomposer(llm, tmp_path / "subtasks.json")
        instr = "pick up the red cube and place it on the plate"
        expected = ["pick up the red cube", "place it on the plate"]
        assert cache.decompose(instr) == expected and server.requests == 1
        sent = server.bodies[-1]
        assert sent["model"] == "tiny-test" and sent["messages"][-1]["content"] == instr
        assert cache.decompose(instr) == expected and server.requests == 1   # from the cache
        again = acvla.CachedDecomposer(acvla.LLMDecomposer(cfg), tmp_path / "subtasks.json")
        assert again.decompose(instr) == expected and server.requests == 1   # from the file
        other = "put the red cube on the plate"
        for mode, calls, why in [("prose", 1, "not JSON"), ("malformed", 1, "not JSON"),
                                 ("500", 1, "HTTP 500"), ("timeout", 1, "within 0.5 s")]:
            server.mode, before = mode, server.requests
            t0 = time.monotonic()
            with pytest.warns(acvla.DecomposeWarning, match="using the rule-based"):
                assert cache.decompose(other) == expected                    # rules fallback
            assert time.monotonic() - t0 < 3.0
            assert server.requests - before == calls, mode                   # one attempt
            assert why in llm.fallbacks[other], (mode, llm.fallbacks[other])
            assert other not in cache.entries                                # not cached
        server.mode = "good"
        assert cache.decompose(other) == expected and other not in llm.fallbacks
        assert json.loads((tmp_path / "subtasks.json").read_text())["entries"][other] == expected
        with pytest.raises(ValueError, match="written by decomposer 'llm:tiny-test'"):
            acvla.CachedDecomposer(acvla.RuleDecomposer(), tmp_path / "subtasks.json")
    finally:
        server.close()
    with pytest.warns(acvla.DecomposeWarning, match="cannot reach"):       # server gone
        dead = acvla.LLMDecomposer(acvla.LLMConfig(url=server.url, model="m", timeout_s=0.5))
        assert dead.decompose("put the red cube on the plate")[0] == "pick up the red cube"
    with pytest.raises(ValueError, match="http"):
        acvla.LLMConfig(url="localhost:8000", model="m")


# ---- datasets, sampler, batch contract ---------------------------------------------------------

def _data_small_dataset(horizon=8):
    demo = _data_piecewise_demo(_DATA_MOVING, _DATA_CLOSED)
    subs = ["pick up the red cube", "place the red cube on the plate"]
    al = acvla.align_demo(demo, subs, 1e-3, acvla.AlignConfig(eps=1e-3))
    return demo, acvla.build_dataset([demo, demo], [al, al], horizon=horizon)


def test_data_subgoal_vectors_point_to_the_next_gripper_change():
    demo, ds = _data_small_dataset()
    vec, valid = acvla.subgoal_vectors(ds)
    x, T = demo["ee_pose"][:, 0], len(demo["actions"])
    for a in (0, T):                                     # both copies of the demo
        for t in range(T):
            goal = 10 if t < 10 else 35 if t < 35 else None   # the grasp, then the release
            assert valid[a + t] == (goal is not None), t
            want = x[goal] - x[t] if goal is not None else 0.0
            assert vec[a + t, 0] == pytest.approx(want, abs=1e-6) and vec[a + t, 1] == 0.0, t


def test_data_chunks_pad_at_segment_end_with_zero_motion_and_last_gripper():
    actions = np.arange(10 * 7, dtype=np.float32).reshape(10, 7)
    chunk = acvla.gather_chunks(actions, np.array([5]), np.array([7]), 4)[0]   # (H, 7)
    np.testing.assert_array_equal(chunk[:2], actions[5:7])
    np.testing.assert_array_equal(chunk[2:, :6], 0.0)
    np.testing.assert_array_equal(chunk[2:, 6], actions[6, 6])
    demo, ds = _data_small_dataset()
    assert ds.instructions == ["pick up the red cube and place it on the plate",
                               "pick up the red cube", "place the red cube on the plate"]
    row = np.flatnonzero((ds.samples[:, acvla.SAMPLE_STEP] == 14)
                         & (ds.samples[:, acvla.SAMPLE_IS_SUB] == 1))[0]
    assert ds.samples[row].tolist() == [14, 18, 1, 0, 1]          # pick segment ends at 18
    raw = acvla.gather_chunks(ds.actions, ds.samples[[row], 0], ds.samples[[row], 1], 8)[0]
    np.testing.assert_array_equal(raw[:4], demo["actions"][14:18])   # 14..17 real
    np.testing.assert_array_equal(raw[4:, :6], 0.0)                 # 18.. no motion of the place
    np.testing.assert_array_equal(raw[4:, 6], 1.0)                  # gripper stays closed
    full = np.flatnonzero((ds.samples[:, 0] == 14) & (ds.samples[:, 4] == 0))[0]
    raw_full = acvla.gather_chunks(ds.actions, ds.samples[[full], 0], ds.samples[[full], 1], 8)[0]
    np.testing.assert_array_equal(raw_full, demo["actions"][14:22])  # the full demo goes on
    end = np.flatnonzero((ds.samples[:, 0] == 57) & (ds.samples[:, 4] == 0))[0]  # episode end
    raw_end = acvla.gather_chunks(ds.actions, ds.samples[[end], 0], ds.samples[[end], 1], 8)[0]
    np.testing.assert_array_equal(raw_end[3:, :6], 0.0)


def test_data_recombined_instructions_swap_only_the_other_subtasks_phrase():
    instructions = [("pick up the red cube and place it on the plate", "a"),
                    ("pick up the blue bowl and place it in the basket", "a"),
                    ("pick up the green cup and place it in the tray", "b")]   # another suite
    demos, als = [], []
    for instr, suite in instructions:
        demo = _data_piecewise_demo(_DATA_MOVING, _DATA_CLOSED)
        demo["meta"] = {"instruction": instr, "suite": suite}
        demos.append(demo)
        als.append(acvla.align_demo(demo, acvla.RuleDecomposer().decompose(instr), 1e-3,
                                    acvla.AlignConfig(eps=1e-3)))
    ds = acvla.build_dataset(demos, als, horizon=8, recombine="suite")
    names = {(ds.instructions[i], k): [ds.instructions[a] for a in alts]
             for (i, k), alts in ds.recombined.items()}
    assert names == {  # during the pick any target, during the place any object (same suite)
        (instructions[0][0], 0): ["pick up the red cube and place it in the basket"],
        (instructions[0][0], 1): ["pick up the blue bowl and place it on the plate"],
        (instructions[1][0], 0): ["pick up the blue bowl and place it on the plate"],
        (instructions[1][0], 1): ["pick up the red cube and place it in the basket"]}
    assert ds.segment[:60].tolist() == [0] * 18 + [1] * 42          # pick ends at the grasp
    rows = np.arange(len(ds))
    g = torch.Generator().manual_seed(0)
    instr = torch.from_numpy(ds.samples[:, acvla.SAMPLE_INSTR].copy())
    out = acvla.recombine(ds, rows, instr, 1.0, g)
    changed = (out != instr).numpy()
    full_ab = (ds.samples[:, acvla.SAMPLE_IS_SUB] == 0) & (ds.samples[:, 0] < 120)
    assert changed.tolist() == full_ab.tolist()      # every full-demo step of suite a, no other
    assert ds.instructions[out[20]] == "pick up the blue bowl and place it on the plate"
    assert torch.equal(acvla.recombine(ds, rows, instr, 0.0, g), instr)
    plain = acvla.build_dataset(demos, als, horizon=8)                    # off: as before
    assert len(plain.instructions) == 9 and not plain.recombined          # 3 full + 6 sub
    np.testing.assert_array_equal(plain.samples[:, [0, 1, 3, 4]], ds.samples[:, [0, 1, 3, 4]])


def test_data_rephrased_instructions_keep_both_phrases_and_touch_full_demos_only():
    demo = _data_piecewise_demo(_DATA_MOVING, _DATA_CLOSED)   # a verb the rules cannot read:
    demo["meta"] = {"instruction": "bring the red cube to the plate", "suite": "a"}
    subtasks = ["pick up the red cube", "place it on the plate"]     # the decomposer's own
    al = acvla.align_demo(demo, subtasks, 1e-3, acvla.AlignConfig(eps=1e-3))
    ds = acvla.build_dataset([demo], [al], horizon=8)
    n = len(ds.instructions)
    alts = acvla.rephrasings(ds)
    assert [ds.instructions[a] for a in alts[0]] == [
        "move the red cube on the plate", "take the red cube and set it on the plate",
        "grab the red cube and drop it on the plate"]
    assert len(alts) == 1 and len(ds.instructions) == n + 3       # sub-tasks are not rephrased
    assert acvla.rephrasings(ds).keys() == alts.keys() and len(ds.instructions) == n + 3
    ids = torch.from_numpy(ds.samples[:, acvla.SAMPLE_INSTR].copy())
    is_sub = torch.from_numpy(ds.samples[:, acvla.SAMPLE_IS_SUB] == 1)
    g = torch.Generator().manual_seed(0)
    out = acvla.rephrase(ids, is_sub, alts, 1.0, g)
    assert ((out != ids) == ~is_sub).all()                        # every full-demo sample, no other
    assert set(out[~is_sub].tolist()) == set(alts[0].tolist())
    assert torch.equal(acvla.rephrase(ids, is_sub, alts, 0.0, g), ids)


def _benchmark_training_alignments():
    """The benchmark's training tasks as demos (meta only) with their ground-truth sub-tasks
    aligned: all that recombinations() reads."""
    demos, als = [], []
    for task in sim_tasks.all_tasks(sim_tasks.TRAIN_SUITES):
        subs = acvla.RuleDecomposer().decompose(task.instruction)
        segs = [acvla.Segment(s, 10 * k, 10 * k + 10, acvla.subtask_kind(s))
                for k, s in enumerate(subs)]
        demos.append({"meta": {"instruction": task.instruction, "suite": task.suite}})
        als.append(acvla.Alignment(subs, np.zeros(0, bool), np.zeros(0), np.zeros(0), [], segs,
                                   np.zeros(0, np.int8)))
    return demos, als


def test_data_recombination_of_train_pairs_never_says_a_scored_instruction():
    scored = {t.instruction for t in sim_tasks.all_tasks(sim_tasks.VAL_SUITES +
                                                         sim_tasks.OOD_SUITES)}
    scored |= {sim_tasks._pick_place(scene, 0, scene, o, r, sim_tasks.STYLE[scene]).instruction
               for scene, pairs in sim_tasks.HELD_OUT.items() for o, r in pairs}
    trained = {t.instruction for t in sim_tasks.all_tasks(sim_tasks.TRAIN_SUITES)}

    def said(rule):
        alts = acvla.recombinations(*_benchmark_training_alignments(), pairs=rule)
        return {s for per_k in alts.values() for strings in per_k.values() for s in strings}

    assert said("suite") & scored                 # the suite's phrases: test strings said
    assert said("train") and said("train") <= trained   # only what some demo is told
    assert not said("train") & scored


def test_no_mask_is_the_mask_probability_zero():
    parse = acvla.build_parser().parse_args
    assert parse(["train", "--no-mask"]).mask_prob == 0.0
    assert parse(["train", "--mask-prob", "1"]).mask_prob == 1.0
    assert acvla.recipe(acvla.TrainConfig(mask_prob=0.5)) != acvla.recipe(acvla.TrainConfig())


def test_recipe_takes_a_relative_and_an_absolute_demo_folder_as_one():
    here = acvla.recipe(acvla.TrainConfig(demos="data/demos"))
    assert acvla.recipe(acvla.TrainConfig(demos=os.path.abspath("data/demos"))) == here
    assert acvla.recipe(acvla.TrainConfig(demos="data/other")) != here


def test_data_collate_returns_the_batch_contract():
    demo, ds = _data_small_dataset(horizon=8)
    rows = np.array([0, 1, 70, len(ds) - 1])
    b = acvla.collate(ds, rows)
    spec = {"third": (torch.uint8, (4, 4, 4, 3)), "wrist": (torch.uint8, (4, 4, 4, 3)),
            "instr": (torch.int64, (4,)),
            "actions": (torch.float32, (4, 8, 7)), "mask_wrist": (torch.bool, (4,)),
            "is_sub": (torch.bool, (4,))}
    assert b.pop("state").shape == (4, 7)                             # raw numpy state
    assert {k: (v.dtype, tuple(v.shape)) for k, v in b.items()} == spec
    steps = ds.samples[rows, acvla.SAMPLE_STEP]
    assert b["third"][:, 0, 0, 0].tolist() == (steps % 60).tolist()  # the image of step t
    assert b["is_sub"].tolist() == ds.samples[rows, acvla.SAMPLE_IS_SUB].astype(bool).tolist()
    assert b["mask_wrist"].tolist() == [ds.mask[s] for s in steps]
    gripper = b["actions"][..., acvla.GRIPPER_DIM]
    assert set(gripper.unique().tolist()) <= {-1.0, 1.0}              # left unnormalised
    all_state = torch.from_numpy(acvla.normalise(ds.state, ds.stats, "state"))
    assert all_state.mean(0).abs().max() < 1e-4                       # z-scored state
    # mask = "place" phase: closed and carrying, not during the grasp hold nor the release
    assert ds.mask[:60].tolist() == [18 <= t < 35 for t in range(60)]


def test_data_stats_survive_a_weights_only_checkpoint(tmp_path):
    _, ds = _data_small_dataset()
    torch.save({"norm": ds.stats, "instructions": ds.instructions}, tmp_path / "c.pt")
    back = torch.load(tmp_path / "c.pt", weights_only=True)
    assert back["norm"] == ds.stats and back["instructions"] == ds.instructions
    a = np.random.default_rng(0).normal(size=(3, 8, 7)).astype(np.float32)
    np.testing.assert_allclose(acvla.unnormalise(acvla.normalise(a, back["norm"], "action"),
                                                 back["norm"], "action"), a, atol=1e-5)


@pytest.mark.parametrize("ratio,batch", [(0.0, 8), (0.25, 8), (0.5, 5), (0.3, 7), (1.0, 6)])
def test_data_sampler_exact_ratio_and_seeded(ratio, batch):
    full, sub = np.arange(0, 50), np.arange(50, 70)
    s = acvla.MixedSampler(full, sub, batch, ratio, np.random.default_rng(3))
    batches = [s.next_batch() for _ in range(40)]
    for b in batches:
        assert len(b) == batch and (b >= 50).sum() == round(ratio * batch)
    twin = acvla.MixedSampler(full, sub, batch, ratio, np.random.default_rng(3))
    assert all(np.array_equal(b, twin.next_batch()) for b in batches)
    other = acvla.MixedSampler(full, sub, batch, ratio, np.random.default_rng(4))
    assert not all(np.array_equal(b, other.next_batch()) for b in batches)
    drawn = np.concatenate(batches)
    if ratio < 1:                        # every full sample once per pass of its pool
        first = drawn[drawn < 50][:50]
        assert sorted(first.tolist()) == list(range(50))


def test_data_sampler_refuses_an_empty_pool():
    with pytest.raises(ValueError, match="use 0"):
        acvla.MixedSampler(np.arange(5), np.zeros(0, np.int64), 4, 0.5, np.random.default_rng(0))
    assert len(acvla.MixedSampler(np.arange(5), np.zeros(0, np.int64), 4, 0.0,
                                  np.random.default_rng(0)).next_batch()) == 4


# ---- CLI, as a user runs it --------------------------------------------------------------------

def _data_write_demo_dir(folder, demos):
    import sim_tasks
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for i, d in enumerate(demos):
        name = f"episode_{i:06d}.npz"
        sim_tasks.save_demo(folder / name, d)
        entries.append({"file": name, "task": d["meta"]["task"], "suite": d["meta"]["suite"],
                        "instruction": d["meta"]["instruction"], "seed": i,
                        "steps": len(d["actions"]), "success": True})
    sim_tasks.write_index(folder, entries)


def test_readme_use_it_on_your_data_runs(capsys):
    import re
    code = re.search(r"## Use it on your data.*?```python\n(.*?)```",
                     (Path(__file__).parent / "README.md").read_text(), re.S).group(1)
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "('pick up the red cube', 0, 27), ('place it on the plate', 27, 60)" in out
    assert "'actions': (32, 8, 7)" in out


def _write_lerobot_v3(root: Path, episodes: list[tuple[str, np.ndarray, np.ndarray]],
                      language: list | None = None) -> None:
    """A LeRobot v3 folder laid out as real ones are: two episodes per data file, two files per
    chunk (data/chunk-000/file-000.parquet, file-001, chunk-001/file-000, ...), one row group
    per episode, meta/info.json with its features and path templates, meta/tasks.parquet,
    meta/episodes/ with its index columns, meta/stats.json, a video file; `language`, if given,
    a language_persistent list per episode. Each episode's frames are stored last to first: the
    reader must sort."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    dim = episodes[0][1].shape[1]
    one = {"shape": [1], "names": None}
    features = {"observation.state": {"dtype": "float32", "shape": [dim], "names": None},
                "action": {"dtype": "float32", "shape": [dim], "names": None},
                "observation.images.top": {"dtype": "video", "shape": [4, 4, 3], "names": None},
                **{k: {"dtype": t, **one} for k, t in [
                    ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                    ("index", "int64"), ("task_index", "int64")]}}
    if language is not None:
        features["language_persistent"] = {"dtype": "language", "shape": [1], "names": None}
    tasks = sorted({t for t, _, _ in episodes})
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.table({"task_index": list(range(len(tasks))), "__index_level_0__": tasks}),
                   root / "meta" / "tasks.parquet")
    meta, files, start = [], {}, 0
    for e, (task, state, action) in enumerate(episodes):
        T, (chunk, file) = len(state), divmod(e // 2, 2)
        t = np.arange(T)[::-1]                                   # last frame first
        cols = {"observation.state": state[t].tolist(), "action": action[t].tolist(),
                "timestamp": pa.array(t / 20, pa.float32()), "frame_index": t,
                "episode_index": np.full(T, e), "index": start + t,
                "task_index": np.full(T, tasks.index(task))}
        if language is not None:
            cols["language_persistent"] = [language[e]] * T
        files.setdefault(f"data/chunk-{chunk:03d}/file-{file:03d}.parquet", []).append(
            pa.table(cols))
        meta.append({"episode_index": e, "tasks": [task], "length": T, "data/chunk_index": chunk,
                     "data/file_index": file, "dataset_from_index": start,
                     "dataset_to_index": start + T})
        start += T
    for path, tables in files.items():
        (root / path).parent.mkdir(parents=True, exist_ok=True)
        with pq.ParquetWriter(root / path, tables[0].schema) as writer:
            for table in tables:                                 # one row group per episode
                writer.write_table(table)
    pq.write_table(pa.Table.from_pylist(meta),
                   root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    (root / "meta" / "info.json").write_text(json.dumps({
        "codebase_version": "v3.0", "fps": 20, "total_episodes": len(episodes),
        "total_frames": start, "total_tasks": len(tasks), "chunks_size": 2,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features}, indent=4))
    (root / "meta" / "stats.json").write_text(json.dumps({"action": {"mean": [0.0] * dim}}))
    video = root / "videos" / "observation.images.top" / "chunk-000" / "file-000.mp4"
    video.parent.mkdir(parents=True)
    video.write_bytes(bytes(range(256)))


def _lerobot_episode(closed=_DATA_CLOSED) -> tuple[str, np.ndarray, np.ndarray]:
    """The piecewise pick-and-place demo as a LeRobot episode: xyz first in an 8-dim state, the
    gripper command at action dim 7. With eps 1e-3 it aligns to pick [0, 18), place [18, 60)."""
    demo = _data_piecewise_demo(_DATA_MOVING, closed)
    T = len(demo["actions"])
    state = np.c_[demo["ee_pose"][:, :3], np.zeros((T, 5))]               # (T, 8) xyz first
    action = np.c_[np.zeros((T, 7)), demo["actions"][:, 6]]               # gripper at dim 7
    return "pick up the red cube and place it on the plate", state, action


def _file_bytes(root: Path) -> dict[str, bytes]:
    """Every file under root, by relative path: a byte-for-byte snapshot of a folder."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_data_align_reads_a_lerobot_v3_folder(tmp_path, capsys):
    demo = _data_piecewise_demo(_DATA_MOVING, _DATA_CLOSED)
    _write_lerobot_v3(tmp_path / "ds", [_lerobot_episode(), _lerobot_episode()])
    demos = acvla.load_lerobot(tmp_path / "ds", gripper="action:7")
    np.testing.assert_allclose(demos[0]["ee_pose"][:, :3], demo["ee_pose"][:, :3])
    np.testing.assert_array_equal(demos[1]["timestamp"], np.arange(60, dtype=np.float32) / 20)
    assert acvla.main(["align", "--lerobot", str(tmp_path / "ds"), "--lerobot-gripper", "action:7",
                       "--eps", "1e-3"]) == 0
    out = capsys.readouterr().out
    assert "aligned 2 / 2 demos" in out and "place it on the plate" in out
    assert acvla.main(["align", "--lerobot", str(tmp_path)]) == 2             # not a dataset
    assert "no meta/info.json" in capsys.readouterr().err


def _row_groups(path: Path) -> list[int]:
    """The rows of each row group of a parquet file."""
    import pyarrow.parquet as pq
    meta = pq.ParquetFile(path).metadata
    return [meta.row_group(g).num_rows for g in range(meta.num_row_groups)]


def _lerobot_subtask_at(rows: list[dict], t: float) -> str | None:
    """A frame's sub-task as LeRobot's active_at resolves it: the 'subtask' row with the latest
    timestamp at or before t."""
    rows = [r for r in rows if r["style"] == "subtask" and r["timestamp"] <= t]
    return max(rows, key=lambda r: r["timestamp"])["content"] if rows else None


def test_data_lerobot_write_labels_every_frame_and_changes_nothing_else(tmp_path, capsys):
    import pyarrow as pa
    import pyarrow.parquet as pq
    src, out = tmp_path / "ds", tmp_path / "out"
    _write_lerobot_v3(src, [_lerobot_episode(), _lerobot_episode(closed=[]), *[
        _lerobot_episode()] * 3])
    before = _file_bytes(src)
    flags = ["--lerobot-gripper", "action:7", "--eps", "1e-3"]
    assert acvla.main(["align", "--lerobot", str(src), "--write", str(out), *flags]) == 0
    report = capsys.readouterr().out
    assert "episode 0: 2 sub-tasks from frames 0, 18" in report
    assert "episode 1: left empty (gripper events [none]" in report
    assert report.strip().splitlines()[-1].startswith(
        f"wrote {out}: 4 episodes labelled, 1 left empty, 300 frames, ")
    assert _file_bytes(src) == before                                   # the source: only read
    demos = acvla.load_lerobot(src, gripper="action:7")
    alignments, _ = acvla.align_demos(demos, acvla.decompose_demos(demos, acvla.RuleDecomposer()),
                                      acvla.AlignConfig(eps=1e-3))
    files = sorted((src / "data").glob("*/*.parquet"))
    assert len(files) == 3 and len({f.parent for f in files}) == 2
    row = pa.struct([pa.field("role", pa.string(), False), ("content", pa.string()),
                     ("style", pa.string()), pa.field("timestamp", pa.float32(), False),
                     ("camera", pa.string()), ("tool_calls", pa.list_(pa.string()))])
    seen = set()
    for f in files:
        old, new = pq.read_table(f), pq.read_table(out / f.relative_to(src))
        assert new.drop_columns(["language_persistent"]).equals(old)    # same rows, same order
        assert new.schema.field("language_persistent").type == pa.list_(row)   # LeRobot's
        assert _row_groups(out / f.relative_to(src)) == _row_groups(f) == [60] * len(set(
            old["episode_index"].to_pylist()))                          # one per episode, kept
        lists = {}
        for e, t, frame, rows in zip(*(new[c].to_pylist() for c in (
                "episode_index", "timestamp", "frame_index", "language_persistent"))):
            al = alignments[e]
            assert rows == lists.setdefault(e, rows)                    # one list per episode
            want = next((s.instruction for s in al.segments if s.start <= frame < s.end), None)
            assert _lerobot_subtask_at(rows, t) == want, (e, frame)
            assert all(r["role"] == "assistant" and r["camera"] is None and r["tool_calls"] is None
                       for r in rows)
            assert al.ok == bool(rows) and len(rows) == len(al.segments)
            seen.add(e)
    assert seen == set(range(5))
    first = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    assert [(r["content"], r["timestamp"]) for r in first["language_persistent"][0].as_py()] == [
        ("pick up the red cube", 0.0), ("place it on the plate", np.float32(18 / 20))]   # by hand
    info = json.loads((out / "meta" / "info.json").read_text())
    source_info = json.loads((src / "meta" / "info.json").read_text())
    assert info == {**source_info, "features": {**source_info["features"], "language_persistent": {
        "dtype": "language", "shape": [1], "names": None}}}
    copied = _file_bytes(out)
    rewritten = {str(f.relative_to(src)) for f in files} | {"meta/info.json"}
    assert {k: v for k, v in copied.items() if k not in rewritten} == {
        k: v for k, v in before.items() if k not in rewritten}      # meta/, videos/: as they were
    assert set(copied) == set(before)
    assert acvla.main(["align", "--lerobot", str(src), "--write", str(out), *flags]) == 2
    err = capsys.readouterr().err
    assert "already exists" in err and err.count("\n") == 1             # one line, no overwrite
    assert _file_bytes(out) == copied


def test_data_lerobot_write_keeps_other_styles_and_replaces_subtasks(tmp_path, capsys):
    import pyarrow.parquet as pq
    plan = {"role": "assistant", "content": "grasp, then carry", "style": "plan",
            "timestamp": 0.0, "camera": None, "tool_calls": None}
    stale = {**plan, "content": "an older sub-task", "style": "subtask", "timestamp": 0.5}
    _write_lerobot_v3(tmp_path / "ds", [_lerobot_episode(), _lerobot_episode(), _lerobot_episode(
        closed=[])], language=[[plan, stale], [stale], [stale, plan]])
    assert acvla.main(["align", "--lerobot", str(tmp_path / "ds"), "--write", str(tmp_path / "o"),
                       "--lerobot-gripper", "action:7", "--eps", "1e-3"]) == 0
    new = [("subtask", "pick up the red cube", 0.0),
           ("subtask", "place it on the plate", float(np.float32(18 / 20)))]   # float32 stamps
    kept = ("plan", "grasp, then carry", 0.0)
    got = {}
    for f in sorted((tmp_path / "o" / "data").glob("*/*.parquet")):
        t = pq.read_table(f)
        assert t.column_names[-1] == "language_persistent" and len(t.column_names) == 8
        for e, rows in zip(t["episode_index"].to_pylist(), t["language_persistent"].to_pylist()):
            assert [(r["style"], r["content"], r["timestamp"]) for r in rows] == got.setdefault(
                e, [(r["style"], r["content"], r["timestamp"]) for r in rows])
    assert got == {0: [kept, *new], 1: new, 2: [kept]}       # episode 2 cannot be cut: no subtask


def test_data_lerobot_write_interrupted_leaves_no_out(tmp_path, capsys, monkeypatch):
    src, out = tmp_path / "ds", tmp_path / "out"
    _write_lerobot_v3(src, [_lerobot_episode()] * 5)                    # three data files
    before = _file_bytes(src)
    flags = ["--lerobot", str(src), "--write", str(out), "--lerobot-gripper", "action:7"]
    real, calls = acvla.with_subtask_column, []

    def interrupted_on_the_second_file(*args):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt                                     # Ctrl-C midway
        return real(*args)
    monkeypatch.setattr(acvla, "with_subtask_column", interrupted_on_the_second_file)
    assert acvla.main(["align", *flags]) == 130
    assert len(calls) == 2 and sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
    monkeypatch.undo()
    script = """if True:
        import os, sys, acvla
        real, calls = acvla.with_subtask_column, []
        def killed_on_the_third_file(*args):
            calls.append(1)
            if len(calls) == 3:
                print("midway", flush=True)
                os.kill(os.getpid(), 9)                      # no handler runs, no cleanup
            return real(*args)
        acvla.with_subtask_column = killed_on_the_third_file
        sys.exit(acvla.main(["align", *sys.argv[1:]]))"""
    run = subprocess.run([sys.executable, "-c", script, *flags], capture_output=True, text=True,
                         cwd=Path(__file__).parent)
    assert run.returncode == -9 and "midway" in run.stdout, run.stderr
    assert not out.exists() and (tmp_path / ".out.partial").is_dir()   # hidden, no OUT
    assert acvla.main(["align", *flags]) == 0                            # then a clean rerun
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "out"]
    assert _file_bytes(src) == before


def test_data_cli_decompose_and_align(tmp_path, capsys):
    assert acvla.main(["decompose", "put both the red cube and the blue cylinder in the tray"]) == 0
    assert json.loads(capsys.readouterr().out) == ["pick up the red cube", "place it in the tray",
                                                   "pick up the blue cylinder", "place it in the tray"]
    demos = _data_expert_demos(3)
    bad = _data_piecewise_demo(range(59), [*range(10, 20), *range(26, 35)])   # a regrasp
    bad["meta"].update(task="synthetic", suite="synthetic", subtasks=demos[0]["meta"]["subtasks"])
    _data_write_demo_dir(tmp_path / "demos", demos + [bad])
    assert acvla.main(["align", "--demos", str(tmp_path / "demos")]) == 0
    text = capsys.readouterr().out
    assert "eps = " in text and "two-means" in text
    assert "aligned 3 / 4 demos; left out 1" in text and "do not match" in text
    assert "gripper " in text and "|" in text                         # the timeline is drawn
    assert align_score.main(["--demos", str(tmp_path / "demos")]) == 0
    assert "within +-2 steps: 5 / 5 = 100.0%" in capsys.readouterr().out  # 1 + 3 + 1 boundaries
    assert acvla.main(["align", "--demos", str(tmp_path / "none")]) == 2
    assert "no index.json" in capsys.readouterr().err


# ==============================================================================================
# acvla model: tokenizer, wrist mask, flow matching
# ==============================================================================================
def _model_live(cfg: PolicyConfig, seed: int = 0) -> VLAPolicy:
    """A model whose every path is active: adaLN-Zero, FiLM and the output layer start at exactly
    zero, which would make the velocity identically 0 and any 'inputs matter' check vacuous."""
    torch.manual_seed(seed)
    model = VLAPolicy(cfg)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    return model


def _model_batch(cfg: PolicyConfig, B: int, seed: int = 0, L: int = 6) -> dict:
    return random_model_batch(cfg, B, torch.Generator().manual_seed(seed), L=L)


def _head_mass(model, pre, x, tau, num_words: int) -> dict:
    """Attention mass of the DiT head per key group, averaged over layers, heads and queries,
    as DiTBlock.record keeps it for the probe."""
    for blk in model.head:
        blk.record = []
    with torch.no_grad():
        model.velocity(pre, x, model.time_conditioning(tau))
    w = torch.stack([blk.record[0] for blk in model.head]).mean(dim=(0, 2, 3))  # (B, Np+H)
    for blk in model.head:
        blk.record = None
    return {g: w[:, s].sum(-1) for g, s in acvla.token_groups(model.cfg, num_words).items()}


# ---------------------------------------------------------------------------------------------
# Tokenizer
# ---------------------------------------------------------------------------------------------
def test_model_tokenizer_round_trip_and_unknown_words():
    tok = Tokenizer.build(["Put the black bowl on the plate.", "pick up the black bowl",
                           "place it on the plate"])
    assert tok.vocab[:2] == ["<pad>", "<unk>"] and len(tok) == 2 + 11
    ids = tok.encode(["put the bowl on the PLATE", "put the mug on the stove", ""])
    assert ids.dtype == torch.long and ids.shape == (3, 6)
    assert tok.decode(ids)[0] == "put the bowl on the plate"  # lower-cased, known words
    assert tok.decode(ids)[1] == "put the <unk> on the <unk>"  # unknown words -> UNK
    assert ids[1, 2] == UNK_ID and ids[2].eq(PAD_ID).all()  # empty text -> all PAD
    assert tok.split("bowl, then plate!") == ["bowl", ",", "then", "plate", "!"]
    tok2 = Tokenizer(list(tok.vocab))  # what the checkpoint stores
    assert torch.equal(tok2.encode(["pick up the plate."]), tok.encode(["pick up the plate."]))
    assert tok.encode(["pick up"], length=5).shape == (1, 5)
    with pytest.raises(ValueError, match="reads at most"):
        tok.encode(["pick up the black bowl"], length=3)
    with pytest.raises(ValueError):
        Tokenizer(["bowl", "<pad>", "<unk>"])


def test_model_tokenizer_docstring_example_runs():
    finder, runner = doctest.DocTestFinder(), doctest.DocTestRunner()
    for t in finder.find(Tokenizer, "Tokenizer", globs={"Tokenizer": Tokenizer}):
        runner.run(t)
    assert runner.tries > 0 and runner.failures == 0


# ---------------------------------------------------------------------------------------------
# Config and shapes
# ---------------------------------------------------------------------------------------------
def test_model_config_validation():
    with pytest.raises(ValueError, match="image-size"):
        PolicyConfig(image_size=16)
    cfg = PolicyConfig(cnn_channels=[8, 16], cnn_strides=[2, 2])  # lists, as from JSON
    assert cfg.cnn_channels == (8, 16)


@pytest.mark.parametrize("size", [32, 64, 96])
def test_model_shapes(size):
    cfg = PolicyConfig.tiny(image_size=size)
    model, b = _model_live(cfg), _model_batch(cfg, 3, L=5)
    B, H, D, Ni, Nt = 3, cfg.horizon, cfg.action_dim, cfg.image_tokens, 1 + 5
    pre = model.encode_prefix(b["third"], b["wrist"], b["state"], b["tokens"], b["mask_wrist"])
    Np = 2 * Ni + Nt + 1
    assert pre.tokens.shape == (B, Np, cfg.width)
    assert pre.head_mask.shape == (B, 1, 1, Np + H) and len(pre.kv) == cfg.head_depth
    assert pre.kv[0][0].shape == (B, cfg.head_heads, Np, cfg.head_width // cfg.head_heads)
    v = model.velocity(pre, torch.randn(B, H, D), model.time_conditioning(torch.rand(B)))
    assert v.shape == (B, H, D)
    a = model.sample_actions(b["third"], b["wrist"], b["state"], b["tokens"], _noise(cfg, B, 0))
    assert a.shape == (B, H, D)
    loss = model(b, torch.Generator().manual_seed(0))
    assert loss.shape == () and torch.isfinite(loss)
    groups = acvla.token_groups(cfg, 5)
    sizes = {g: s.stop - s.start for g, s in groups.items()}
    assert sizes == dict(third=Ni, wrist=Ni, text=Nt, state=1, actions=H)
    assert groups["actions"].stop == Np + H


def test_model_film_puts_the_words_into_the_image_features():
    """FiLM grounding is live: other words change the camera features, and the finger opening
    changes what is read from the words (the FiLM input takes words and state, never pixels)."""
    cfg = PolicyConfig.tiny()
    model, b = _model_live(cfg), _model_batch(cfg, 2)
    other = torch.flip(b["tokens"], dims=[1])
    film = lambda tok, state: model.film_reader(*model.text(tok), state)  # noqa: E731
    feats = lambda f: model.cam_third(b["third"], f)  # noqa: E731
    assert not torch.allclose(feats(film(b["tokens"], b["state"])), feats(film(other, b["state"])))
    closed = b["state"].clone()
    closed[:, -1] += 2.0
    assert not torch.allclose(film(b["tokens"], b["state"]), film(b["tokens"], closed))
    pre = lambda tok: model.encode_prefix(b["third"], b["wrist"], b["state"], tok).tokens  # noqa
    assert not torch.allclose(pre(b["tokens"]), pre(other))


# ---------------------------------------------------------------------------------------------
# Wrist-masked attention (paper Sec. 3.3)
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cfg", [PolicyConfig.tiny(), PolicyConfig()], ids=["tiny", "default"])
def test_model_wrist_mask_is_exact(cfg):
    """With mask_wrist set no wrist pixel can change any output, bit for bit; without, they do."""
    model, b = _model_live(cfg), _model_batch(cfg, 4)
    mask = torch.tensor([True, False, True, False])
    wrist2 = torch.randint(0, 256, b["wrist"].shape, generator=torch.Generator().manual_seed(9),
                           dtype=torch.uint8)

    def outputs(wrist):
        pre = model.encode_prefix(b["third"], wrist, b["state"], b["tokens"], mask)
        x = torch.randn(4, cfg.horizon, cfg.action_dim, generator=torch.Generator().manual_seed(1))
        v = model.velocity(pre, x, model.time_conditioning(torch.full((4,), 0.3)))
        a = model.sample_actions(b["third"], wrist, b["state"], b["tokens"], _noise(cfg, 4, 2),
                                 mask)
        mass = _head_mass(model, pre, x, torch.full((4,), 0.3), b["tokens"].shape[1])
        return v, a, mass

    (v1, a1, p1), (v2, a2, p2) = outputs(b["wrist"]), outputs(wrist2)
    m, u = mask, ~mask
    assert torch.equal(v1[m], v2[m]) and torch.equal(a1[m], a2[m])  # masked: bit-identical
    assert not torch.allclose(v1[u], v2[u]) and not torch.allclose(a1[u], a2[u])  # live wrist
    assert torch.equal(p1["wrist"][m], torch.zeros(2))  # the head gives wrist tokens no weight
    assert (p1["wrist"][u] > 0).all()
    assert all(torch.equal(p1[k][m], p2[k][m]) for k in p1)

    # the loss of an all-masked batch, with the same noise draws, is bit-identical too
    def loss(wrist):
        batch = {**b, "wrist": wrist, "mask_wrist": torch.ones(4, dtype=torch.bool)}
        return model(batch, torch.Generator().manual_seed(3))
    assert torch.equal(loss(b["wrist"]), loss(wrist2))
    model.zero_grad()
    loss(b["wrist"]).backward()  # and the wrist encoder learns nothing from masked samples
    assert all(p.grad is None or not p.grad.any() for p in model.cam_wrist.parameters())
    assert any(p.grad is not None and p.grad.any() for p in model.cam_third.parameters())
    # ... and mask_wrist=None (inference default) means "not masked"
    a3 = model.sample_actions(b["third"], b["wrist"], b["state"], b["tokens"], _noise(cfg, 4, 2))
    a4 = model.sample_actions(b["third"], b["wrist"], b["state"], b["tokens"], _noise(cfg, 4, 2),
                              torch.zeros(4, dtype=torch.bool))
    assert torch.equal(a3, a4) and not torch.equal(a3[m], a1[m])


def test_model_no_nan_with_mask_and_padding():
    cfg = PolicyConfig.tiny()
    model, b = _model_live(cfg), _model_batch(cfg, 3)
    b["tokens"][1] = PAD_ID  # an empty instruction: only the summary text token remains
    b["tokens"][2, 2:] = PAD_ID
    b["mask_wrist"] = torch.ones(3, dtype=torch.bool)  # and every wrist token removed
    loss = model(b, torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss)
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    a = model.sample_actions(b["third"], b["wrist"], b["state"], b["tokens"], _noise(cfg, 3, 0),
                             b["mask_wrist"])
    assert torch.isfinite(a).all()


def test_model_attend_masked_rows_match_explicit_softmax():
    """SDPA with a boolean key mask == explicit masked softmax, masked keys get weight 0."""
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 3, n, 8, generator=g) for n in (5, 7, 7))
    mask = torch.ones(2, 1, 1, 7, dtype=torch.bool)
    mask[0, ..., 2:6] = False  # most keys of sample 0 masked
    fast = attend(q, k, v, mask)
    w = acvla.attention_weights(q, k, mask)
    slow = w @ v
    assert torch.isfinite(fast).all() and torch.allclose(fast, slow, atol=1e-6)
    assert torch.equal(w[0, ..., 2:6], torch.zeros_like(w[0, ..., 2:6]))
    assert torch.allclose(w.sum(-1), torch.ones(2, 3, 5))


def test_model_attention_weights_use_forward_math():
    cfg = PolicyConfig.tiny()
    model, b = _model_live(cfg), _model_batch(cfg, 2)
    pre = model.encode_prefix(b["third"], b["wrist"], b["state"], b["tokens"], b["mask_wrist"])
    x, tau = torch.randn(2, cfg.horizon, cfg.action_dim), torch.rand(2)
    v = model.velocity(pre, x, model.time_conditioning(tau))
    for blk in model.head:
        blk.record = []
    v_attn = model.velocity(pre, x, model.time_conditioning(tau))
    assert torch.allclose(v, v_attn, atol=1e-5) and all(len(blk.record) == 1 for blk in model.head)
    for blk in model.head:
        blk.record = None
    groups = _head_mass(model, pre, x, tau, b["tokens"].shape[1])
    assert torch.allclose(sum(groups.values()), torch.ones(2), atol=1e-5)


# ---------------------------------------------------------------------------------------------
# Flow matching: convention, eq. 3, eq. 4, and "does it learn"
# ---------------------------------------------------------------------------------------------
def test_model_tau_distribution():
    cfg = PolicyConfig()
    tau = sample_tau(200_000, cfg, torch.Generator().manual_seed(0))
    assert tau.min() >= 0 and tau.max() <= cfg.tau_max
    # tau = s (1 - u), u ~ Beta(1.5, 1): E[tau] = s (1 - 1.5/2.5), P(tau < s/2) = 1 - 0.5^1.5
    assert abs(tau.mean().item() - 0.999 * 0.4) < 3e-3
    assert abs((tau < 0.999 / 2).float().mean().item() - (1 - 0.5 ** 1.5)) < 3e-3


def test_model_flow_loss_is_eq3():
    """x_tau = tau*A + (1-tau)*eps with target A - eps, drawing tau then eps from the generator."""
    cfg = PolicyConfig.tiny()
    model, b = _model_live(cfg), _model_batch(cfg, 4)
    loss = model(b, torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(5)
    tau = sample_tau(4, cfg, g)
    eps = torch.randn(b["actions"].shape, generator=g)
    A, t = b["actions"], tau[:, None, None]
    pre = model.encode_prefix(b["third"], b["wrist"], b["state"], b["tokens"], b["mask_wrist"])
    v = model.velocity(pre, t * A + (1 - t) * eps, model.time_conditioning(tau))
    want = ((v - (A - eps)) ** 2).mean()
    assert torch.allclose(loss, want, atol=1e-6), "flow_loss does not follow eq. 3's convention"


def test_model_sampler_is_eq4():
    """sample_actions == a hand-written Euler loop over velocity() from tau=0 with step 1/K."""
    K = 4
    cfg = PolicyConfig.tiny(num_euler_steps=K)
    model, b = _model_live(cfg), _model_batch(cfg, 2)
    got = model.sample_actions(b["third"], b["wrist"], b["state"], b["tokens"], _noise(cfg, 2, 1))
    with torch.no_grad():
        pre = model.encode_prefix(b["third"], b["wrist"], b["state"], b["tokens"])
        x = torch.randn(2, cfg.horizon, cfg.action_dim, generator=torch.Generator().manual_seed(1))
        for k in range(K):
            x = x + model.velocity(pre, x, model.time_conditioning(torch.full((2,), k / K))) / K
    assert torch.allclose(got, x, atol=1e-5)


@pytest.fixture
def _model_one_thread():
    """Tiny tensors run faster on one thread (no OpenMP hand-offs), much faster when other jobs
    share the CPU; restored afterwards so that other tests keep their setting."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def test_model_flow_overfit_recovers_chunks(_model_one_thread):
    """Does it learn: 4 fixed (observation, chunk) pairs, 300 AdamW steps; the loss falls 10x
    and K=10 Euler steps from fresh noise land on each sample's own chunk: mean abs error < 0.15
    (chunks are N(0, 1), so distinct chunks are ~1.1 apart; 0.04-0.08 when written)."""
    cfg = PolicyConfig.tiny(image_size=32)
    torch.manual_seed(0)
    model = VLAPolicy(cfg)
    b = _model_batch(cfg, 4, seed=1)
    b["mask_wrist"] = torch.tensor([False, True, False, False])
    rep = {k: v.repeat_interleave(4, 0) for k, v in b.items()}  # 4 noise draws per chunk a step
    steps = 300
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 3e-3, total_steps=steps, pct_start=0.1)
    g = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(steps):
        loss = model(rep, g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert last < 0.1 * first, f"flow loss fell only from {first:.3f} to {last:.3f}"
    a = model.sample_actions(b["third"], b["wrist"], b["state"], b["tokens"], _noise(cfg, 4, 123),
                             b["mask_wrist"])
    err = (a - b["actions"]).abs().mean(dim=(1, 2))  # (4,)
    dist = (a[:, None] - b["actions"][None]).abs().mean(dim=(2, 3))  # (4, 4) to every chunk
    print("overfit: loss", first, "->", last, "mean abs error per chunk", err.tolist())
    assert (err < 0.15).all(), f"sampled chunks off by {err.tolist()} (mean abs)"
    assert torch.equal(dist.argmin(1), torch.arange(4)), "a sample landed on another's chunk"


# ==============================================================================================
# acvla training, checkpoints, evaluation, CLI, DDP
# ==============================================================================================
@pytest.fixture(scope="module")
def _train_demos(tmp_path_factory):
    """One 32 px expert demo per training task, shared by the training tests (~2 s)."""
    import sim_tasks
    folder = tmp_path_factory.mktemp("demos")
    sim_tasks.generate_demos(folder, sim_tasks.TRAIN_SUITES, episodes=1, image_size=32, log=lambda *_: None)
    return folder


def _train_cfg(demos, out, **kw):
    return acvla.TrainConfig(**{**acvla.TINY, **dict(demos=str(demos), out=str(out), demos_per_task=1,
                                                     steps=6, warmup=2, log_every=3, ckpt_every=100),
                                **kw})


def test_generated_demos_are_the_same_for_every_training_seed(_train_demos, tmp_path):
    """A fresh folder made by `train --seed 3` holds seed 0's demos, so seeds share their data."""
    cfg = _train_cfg(tmp_path / "demos", "unused", seed=3)
    folder = acvla.ensure_demos(cfg, log=lambda *_: None)
    names = sorted(p.name for p in folder.glob("*.npz"))
    assert names == sorted(p.name for p in _train_demos.glob("*.npz"))
    a, b = np.load(folder / names[0]), np.load(_train_demos / names[0])
    assert np.array_equal(a["actions"], b["actions"]) and np.array_equal(a["third"], b["third"])


def test_training_warns_on_demos_made_with_other_kicks(_train_demos, monkeypatch):
    import sim_tasks
    cfg, quiet = _train_cfg(_train_demos, "unused"), lambda *_: None
    with warnings.catch_warnings():
        warnings.simplefilter("error")                 # the benchmark's own demos: no warning
        acvla.prepare_dataset(cfg, acvla.RuleDecomposer(), log=quiet)
    monkeypatch.setattr(sim_tasks, "DEMO_ARRIVAL_KICK", 0.0)   # as if the folder predated the kicks
    with pytest.warns(UserWarning, match=r"\(action noise, arrival kick\) \(0.006, 0.1\)"):
        acvla.prepare_dataset(cfg, acvla.RuleDecomposer(), log=quiet)


def test_train_resume_continues_exactly(_train_demos, tmp_path):
    quiet = lambda *a, **k: None
    straight = acvla.train(_train_cfg(_train_demos, tmp_path / "a"), log=quiet)
    cfg = _train_cfg(_train_demos, tmp_path / "b")
    half = acvla.load_checkpoint(acvla.train(cfg, stop_at=3, log=quiet))
    assert half["step"] == 3
    resumed = acvla.train(cfg, resume=True, log=quiet)
    a, b = acvla.load_checkpoint(straight), acvla.load_checkpoint(resumed)
    assert a["step"] == b["step"] == 6
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert all(torch.equal(x, y) for x, y in zip(a["ema"], b["ema"]))
    # the run really trained: weights moved after the step-3 checkpoint
    h = half["model"]
    assert any(not torch.equal(h[k], a["model"][k]) for k in h)
    # self-describing: a policy loads from the file alone
    policy = acvla.load_policy(straight)
    assert policy.image_size == 32 and policy.tokenizer.vocab == a["vocab"]


def test_train_subgoal_loss_resumes_exactly_and_adds_no_policy_weight(_train_demos, tmp_path):
    quiet = lambda *a, **k: None
    plain = acvla.load_checkpoint(acvla.train(_train_cfg(_train_demos, tmp_path / "p", subgoal=0.0),
                                              log=quiet))
    straight = acvla.load_checkpoint(acvla.train(_train_cfg(_train_demos, tmp_path / "a", subgoal=0.2),
                                                 log=quiet))
    cfg = _train_cfg(_train_demos, tmp_path / "b", subgoal=0.2)
    acvla.train(cfg, stop_at=3, log=quiet)
    resumed = acvla.load_checkpoint(acvla.train(cfg, resume=True, log=quiet))
    assert straight["model"].keys() == plain["model"].keys()     # the policy is the same network
    assert all(torch.equal(straight["model"][k], resumed["model"][k]) for k in plain["model"])
    assert torch.equal(straight["subgoal_head"]["weight"], resumed["subgoal_head"]["weight"])
    assert any(not torch.equal(straight["model"][k], plain["model"][k]) for k in plain["model"])


def test_policy_noise_is_per_episode(_train_demos, tmp_path):
    """An episode's actions depend on its own seed, not on which episodes share its batch."""
    policy = acvla.load_policy(acvla.train(_train_cfg(_train_demos, tmp_path / "run"),
                                           log=lambda *a, **k: None))
    obs = [sim_tasks.TaskEnv("goal/0", policy.image_size).reset(s) for s in (0, 1)]
    instr = sim_tasks.get_task("goal/0").instruction

    def first_actions(observations, seeds):
        policy.reset(seeds)
        return policy.act_batch(observations, [instr] * len(seeds))

    pair, alone = first_actions(obs, [5, 7]), first_actions(obs[1:], [7])
    assert np.allclose(pair[1], alone[0], atol=1e-5)
    assert not np.allclose(alone[0], first_actions(obs[1:], [8])[0], atol=1e-3)


def test_checkpoint_errors_are_clear(_train_demos, tmp_path, capsys):
    ckpt = acvla.train(_train_cfg(_train_demos, tmp_path / "run"), log=lambda *a, **k: None)
    with pytest.raises(ValueError, match="other settings .*sub_ratio"):
        acvla.train(_train_cfg(_train_demos, tmp_path / "run", sub_ratio=0.25), resume=True,
                    log=lambda *a, **k: None)
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(ckpt.read_bytes()[:1000])
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        acvla.load_checkpoint(bad)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(ValueError, match=f"not {acvla.CKPT_FORMAT}"):
        acvla.load_checkpoint(other)
    with pytest.raises(ValueError, match="no checkpoint at"):
        acvla.load_checkpoint(tmp_path / "missing.pt")
    capsys.readouterr()
    assert acvla.main(["eval", "--ckpt", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a readable" in err


def test_train_config_validation():
    with pytest.raises(ValueError, match="sub-ratio"):
        acvla.TrainConfig(sub_ratio=1.5)
    with pytest.raises(ValueError, match="exec-steps"):
        acvla.TrainConfig(exec_steps=9, horizon=8)
    with pytest.raises(ValueError, match="mask-prob"):
        acvla.TrainConfig(mask_prob=1.5)
    with pytest.raises(ValueError, match="proprio"):
        acvla.TrainConfig(proprio="joints")


def test_policy_state_hides_the_pose_only():
    state = torch.arange(14.0).reshape(2, 7)   # what the model does to its state input
    assert torch.equal(acvla.policy_state(state, "full"), state)
    seen = acvla.policy_state(state, "gripper")
    assert torch.equal(seen[:, 6], state[:, 6]) and not seen[:, :6].any()
    seen = acvla.policy_state(state, "height")
    assert torch.equal(seen[:, 2::4], state[:, 2::4]) and not seen[:, [0, 1, 3, 4, 5]].any()
    default = acvla.TrainConfig().policy_config(64, 24).proprio   # a lift that knows it is done
    assert torch.equal(acvla.policy_state(state, default), seen)


def test_model_inputs_noise_only_in_training():
    stats = acvla.compute_norm_stats(np.random.default_rng(0).normal(size=(100, 7)),
                                     np.random.default_rng(1).normal(size=(100, 7)))
    B = 4000
    imgs = torch.zeros(B, 4, 4, 3, dtype=torch.uint8)
    state = np.tile(np.asarray(stats["state_mean"], np.float32), (B, 1))
    tokens = torch.tensor([[2, 3], [4, 0]])[torch.arange(B) % 2]
    clean = acvla.model_inputs(imgs, imgs, state, tokens, stats, "cpu")
    assert not clean["state"].any() and torch.equal(clean["tokens"], tokens)  # z-scored mean
    noisy = acvla.model_inputs(imgs, imgs, state, tokens, stats, "cpu", 0.2,
                               torch.Generator().manual_seed(0))
    assert abs(noisy["state"].std().item() - 0.2) < 0.01
    again = acvla.model_inputs(imgs, imgs, state, tokens, stats, "cpu", 0.2,
                               torch.Generator().manual_seed(0))
    assert torch.equal(noisy["state"], again["state"])                   # seeded


def test_wrist_mask_is_drawn_for_place_samples_only():
    place = torch.arange(4000) % 4 == 0
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    half = acvla.wrist_mask(place, 0.5, g())
    assert torch.equal(acvla.wrist_mask(place, 1.0, g()), place)
    assert not acvla.wrist_mask(place, 0.0, g()).any()
    assert not (half & ~place).any()                                  # never outside "place"
    assert abs(half.sum().item() / place.sum().item() - 0.5) < 0.05
    assert torch.equal(half, acvla.wrist_mask(place, 0.5, g()))       # seeded


def test_lr_schedule_warms_up_then_decays():
    cfg = acvla.TrainConfig(steps=1000, warmup=100, lr=1e-3)
    lrs = [acvla.lr_at(s, cfg.lr, cfg.warmup, cfg.steps) for s in range(1000)]
    assert lrs[0] == pytest.approx(1e-5) and lrs[99] == pytest.approx(1e-3)
    assert all(a >= b for a, b in zip(lrs[100:], lrs[101:]))
    assert lrs[-1] == pytest.approx(1e-4, rel=0.01)


def test_cli_train_and_eval_smoke(_train_demos, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sim_tasks.Task, "max_steps", property(lambda task: 12))  # short episodes
    out = tmp_path / "run"
    assert acvla.main(["train", "--tiny", "--demos", str(_train_demos), "--demos-per-task", "1",
                       "--steps", "4", "--log-every", "2", "--out", str(out), "--eval-episodes", "1"]) == 0
    stdout = capsys.readouterr().out
    assert "| Model | Spatial | Goal | Object | Long | Spatial-Val | Goal-Val | Spatial-OOD |" in stdout
    assert "ETA" in stdout and (out / "eval.json").exists() and "loss by step: 2: " in stdout
    assert acvla.main(["eval", "--ckpt", str(out / "checkpoint.pt"), "--suites", "goal_ood",
                       "--episodes", "1"]) == 0
    assert json.loads((out / "eval.json").read_text())["suites"].keys() == {"goal_ood"}
    # the same checkpoint drives piper.py's control loop in a dry run (no arm, nothing sent)
    r = subprocess.run([sys.executable, "piper.py", "run", "--dry-run", "--ckpt", str(out / "checkpoint.pt"),
                        "--instruction", "put the red cube in the bowl", "--steps", "3",
                        "--ready", "0", "0.05", "0.06"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (r.stdout + r.stderr)[-2000:]


def _readme_commands() -> list[list[str]]:
    """Every `python X.py ...`, `python -m experiments.X ...` and `torchrun ... X.py ...` line of
    README's code blocks, as argv (a module's argv starts with its name)."""
    import shlex
    out = []
    text = (Path(__file__).parent / "README.md").read_text().replace("\\\n", " ")
    for line in text.splitlines():
        if not line.startswith("    "):                       # code blocks are indented
            continue
        line = line.strip().split("  #")[0]
        for part in line.split("&&"):
            words = shlex.split(part.strip())
            py = [i for i, w in enumerate(words) if w.endswith(".py")]
            if words[:2] == ["python", "-m"] and words[2].startswith("experiments."):
                out.append(words[2:])
            elif words and words[0] in ("python", "torchrun") and py:
                out.append(words[py[0]:])
    return out


def _parsers() -> dict:
    """Every command line of the project -> its argparse builder."""
    import importlib
    names = ("ablate", "views", "probe", "swap", "align_score", "pictures", "bench", "table2",
             "paired")
    return {"acvla.py": acvla.build_parser, "sim_tasks.py": sim_tasks.build_parser,
            "piper.py": piper.build_parser,
            **{f"experiments.{n}": importlib.import_module(f"experiments.{n}").build_parser
               for n in names}}


def test_cli_every_readme_command_parses():
    parsers = _parsers()
    commands = [c for c in _readme_commands() if c[0] in parsers]
    assert {c[0] for c in commands} == set(parsers) and len(commands) >= 25
    for words in commands:
        try:
            parsers[words[0]]().parse_args(words[1:])
        except SystemExit:
            pytest.fail(f"README command does not parse: {' '.join(words)}")


def test_cli_every_flag_has_help():
    import argparse
    n = 0
    for name, make in _parsers().items():
        parser = make()
        sub = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        for cmd, p in (sub[0].choices.items() if sub else [(name, parser)]):
            n += 1
            for action in p._actions:
                if action.dest != "help":
                    assert action.help and action.help.strip(), f"{cmd} {action.option_strings}"
    assert n >= 16                                            # every command was looked at


def test_cli_bad_input_gets_one_line_before_any_work(_train_demos, tmp_path, capsys):
    ckpt = str(acvla.train(_train_cfg(_train_demos, tmp_path / "run"), log=lambda *a, **k: None))
    bad = [(["eval", "--ckpt", ckpt, "--episodes", "0"], "--episodes 0"),
           (["eval", "--ckpt", ckpt, "--seeds", "abc"], "--seeds 'abc'"),
           (["eval", "--ckpt", ckpt, "--suites", ""], "--suites ''"),
           (["eval", "--ckpt", ckpt, "--out", str(tmp_path / "missing" / "x.json")], "--out"),
           (["eval", "--ckpt", ckpt, "--device", "nonsense"], "--device nonsense"),
           (["train", "--steps", "0"], "--steps 0"), (["train", "--sub-ratio", "2"], "--sub-ratio"),
           (["train", "--recombine", "-1"], "--recombine -1"),
           (["train", "--rephrase", "2"], "--rephrase 2"),
           (["train", "--image-size", "128"], "--image-size 128"),
           (["train", "--tiny", "--demos", str(_train_demos), "--out", str(tmp_path / "x")],
            "demos per task"),
           (["eval", "--ckpt", ckpt, "--exec-steps", "0"], "--exec-steps 0"),
           (["eval", "--ckpt", ckpt, "--paraphrase", "--suites", "goal,long"], "long/0")]
    if not torch.cuda.is_available():
        bad.append((["eval", "--ckpt", ckpt, "--device", "cuda"], "no CUDA"))
    for argv, says in bad:
        t0 = time.time()
        assert acvla.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and says in err, (argv, err)
        assert time.time() - t0 < 5, argv                       # refused before any rollout
    # a second run into the same folder moves the first one aside, said aloud
    logs = []
    acvla.train(_train_cfg(_train_demos, tmp_path / "run"), log=logs.append)
    old = [p for p in (tmp_path / "run").iterdir() if p.name.startswith("old-")]
    assert len(old) == 1 and (old[0] / "checkpoint.pt").exists()
    assert any("held an earlier run" in str(line) for line in logs)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_cli_ctrl_c_or_kill_in_training_saves_and_says_how_to_resume(_train_demos, tmp_path, sig):
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "acvla.py", "train", "--tiny", "--demos",
                          str(_train_demos), "--demos-per-task", "1", "--steps", "100000",
                          "--log-every", "5", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.time() + 120
    while time.time() < deadline and not (p.stdout.readline() or "step").startswith("step"):
        pass                                                  # the first progress line
    p.send_signal(sig)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, stderr[-2000:]
    assert "--resume to continue" in stdout and "Traceback" not in stderr
    step = acvla.load_checkpoint(out / "checkpoint.pt")["step"]
    assert step >= 5 and f"interrupted at step {step}" in stdout


def test_ddp_two_cpu_processes(_train_demos, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                        "--master_port", "29517", "acvla.py", "train", "--tiny",
                        "--demos", str(_train_demos), "--demos-per-task", "1", "--steps", "3",
                        "--log-every", "1", "--out", str(out), "--eval-episodes", "0"],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    assert "x 2:" in r.stdout                               # both processes took part
    ck = acvla.load_checkpoint(out / "checkpoint.pt")
    assert ck["step"] == 3 and all(torch.isfinite(v).all() for v in ck["model"].values())


class _ClosingPolicy:
    """Closes the fingers at once and records, per call, what it was told and the opening."""
    image_size = 32

    def reset(self, episode_seeds):
        self.told = []

    def needs_images(self, episode):
        return True

    def act_batch(self, obs, instructions, episodes):
        self.told.append((instructions[0], float(obs[0]["gripper"])))
        a = np.zeros((len(obs), 7), np.float32)
        a[:, 6] = sim_tasks.GRIPPER_CLOSE
        return a


def test_rollout_swaps_the_instruction_once_the_fingers_have_stayed_closed():
    task, place = sim_tasks.TASKS["goal_ood"][0], "put the blue cylinder in the tray"
    policy = _ClosingPolicy()
    sim_tasks.rollout(policy, task.id, [0], place_instruction=place, swap_after=3)
    told = [words for words, _ in policy.told]
    first = next(k for k, (_, g) in enumerate(policy.told) if g < sim_tasks.HELD_BELOW)
    assert 0 < first < len(told) - 10
    assert told[:first + 2] == [task.instruction] * (first + 2)   # closed 1 and 2 steps: own words
    assert set(told[first + 2:]) == {place}                       # the 3rd closed step on: swapped
    sim_tasks.rollout(policy, task.id, [0])                       # no place instruction: never
    assert {words for words, _ in policy.told} == {task.instruction}


def test_paraphrase_is_libero_other_phrasing_in_trained_words_and_evaluate_tells_it():
    trained_words = {w for t in sim_tasks.all_tasks(sim_tasks.TRAIN_SUITES) for w in t.instruction.split()}
    decompose = acvla.RuleDecomposer().decompose
    for task in sim_tasks.all_tasks(sim_tasks.SUITES[:2] + sim_tasks.VAL_SUITES + sim_tasks.OOD_SUITES):
        other = sim_tasks.paraphrase(task)
        assert other != task.instruction and set(other.split()) <= trained_words
        assert other.startswith("put " if task.instruction.startswith("pick up ") else "pick up ")
        if task.scene == "goal":                     # no location words: the same sub-tasks
            assert decompose(other) == decompose(task.instruction)
    assert sim_tasks.paraphrase(sim_tasks.TASKS["goal_ood"][0]) == \
        "pick up the red cube and place it in the basket"
    with pytest.raises(ValueError, match="one pick-and-place"):
        sim_tasks.evaluate(_ClosingPolicy(), ("goal_ood", "long"), episodes=1, paraphrased=True)
    policy = _ClosingPolicy()
    res = sim_tasks.evaluate(policy, ("object",), episodes=1, paraphrased=True, log=lambda *_: None)
    assert res["paraphrased"] and {w for w, _ in policy.told} == \
        {sim_tasks.paraphrase(sim_tasks.TASKS["object"][-1])}   # told the last task's paraphrase


# ==============================================================================================
# piper: codec, transports, the test arm, safety
# ==============================================================================================
import errno  # noqa: E402
import queue  # noqa: E402
import struct  # noqa: E402  (the test arm packs its own feedback)
from collections import deque  # noqa: E402

_PIPER_DIR = os.path.dirname(os.path.abspath(__file__))
# A ready point the PIPER reaches with the gripper down (J5 61 deg): the default one, 0.12 m above
# a table the arm stands on, needs J5 = 79 deg, beyond the protocol sheet's 70.
_PIPER_CFG = dict(ready_w=(0.0, 0.05, 0.06), speed_pct=100)
_PIPER_READY = ("--ready", "0", "0.05", "0.06")


def _piper_wait(predicate, timeout_s=2.0):
    """Poll predicate until true or timeout_s (tests never hang); returns its last value."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(0.005)


class _PiperMemoryBus:
    """In-memory CAN: a frame one port sends reaches every other port (not itself); `log` keeps
    the last frames as (monotonic time, sender name, frame)."""

    def __init__(self):
        self.ports, self.lock, self.log = [], threading.Lock(), deque(maxlen=20_000)

    def open(self, name="port"):
        port = _PiperMemoryPort(self, name)
        with self.lock:
            self.ports.append(port)
        return port


class _PiperMemoryPort:
    """One node's connection to a _PiperMemoryBus (a piper transport); an unread port drops
    frames past 10,000."""

    def __init__(self, bus, name):
        self.name, self.bus, self.queue = f"memory:{name}", bus, queue.Queue(maxsize=10_000)

    def send(self, frame):
        frame = piper.Frame(frame.can_id, bytes(frame.data))
        with self.bus.lock:
            t = time.monotonic()
            self.bus.log.append((t, self.name, frame))
            for port in self.bus.ports:
                if port is not self and not port.queue.full():
                    port.queue.put_nowait((frame, t))

    def recv(self, timeout_s):
        with contextlib.suppress(queue.Empty):
            return self.queue.get(timeout=timeout_s) if timeout_s > 0 else self.queue.get_nowait()
        return None

    def close(self):
        with self.bus.lock:
            if self in self.bus.ports:
                self.bus.ports.remove(self)


class _PiperTestArm:
    """The PIPER the tests drive, on a memory bus port, feedback at ~200 Hz. Its joints start at
    the rest pose (all 0) unless q says otherwise, stay in the protocol sheet's limits and move
    at most MAX_JOINT_SPEED x the 0x151 speed % (3 rad/s at 100 %): in MOVE J all arrive together;
    in MOVE P each heads for the joints IK gives for the 0x152-0x154 target, J1 on the branch that
    faces the wrist, as the arm's IK, so J1 turns through a flip when the wrist crosses the base
    axis. Drivers enable enable_delay_s after 0x471; a mode change takes mode_delay_s; 0x150 01
    stops it. The end pose is FK(q), sag_m low. Faults to set: arm_status, err_code,
    driver_bits (6), gripper_bits, teach_input (deaf to commands), ignore_mode, mute."""

    def __init__(self, port, q=None, enable_delay_s=0.05, mode_delay_s=0.03, sag_m=0.0):
        self.port, self.enable_delay_s, self.mode_delay_s, self.sag_m = port, enable_delay_s, mode_delay_s, sag_m
        self.q = np.zeros(6) if q is None else np.array(q, dtype=float)
        self.goal = self.enable_at = self.mode_at = None  # (6,) joints heading for; when things happen
        self.enabled = self.teach_input = self.mute = self.ignore_mode = False
        self.ctrl_mode, self.move_mode, self.speed_pct, self.arm_status, self.err_code = 0, 0, 0, 0, 0
        self.driver_bits, self.gripper_bits, self.gripper_m = [0] * 6, 0, 0.0
        self.lowest_tip_z, self.j1_travel = math.inf, 0.0
        self._parts, self._lo, self._hi = {}, *np.transpose(piper.JOINT_LIMITS_RAD)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="piper-test-arm", daemon=True)

    def start(self):
        self._thread.start()
        return self

    def close(self):
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.port.close()

    def flange(self):  # sag_m low once it holds a target
        return piper.forward_kinematics(self.q) - [0, 0, self.sag_m * (self.goal is not None), 0, 0, 0]

    def _loop(self):
        tick, last = 0, time.monotonic()
        while not self._stop.wait(0.005):
            while (got := self.port.recv(0)) is not None:
                self._handle(*got[0])
            now = time.monotonic()
            self._step(now, now - last)
            for frame in () if self.mute else self._feedback(drivers=tick % 5 == 0):
                self.port.send(frame)
            tick, last = tick + 1, now

    def _ik_goal(self, flange):
        wrist = piper.tip_to_flange(flange, piper.WRIST_TO_FLANGE_M)
        seed = np.r_[math.atan2(wrist[1], wrist[0]), self.q[1:]]  # the IK's J1 faces the wrist
        q, _ = piper.inverse_kinematics(flange, seed, iterations=20)
        return np.clip(piper.wrap_angle(q), self._lo, self._hi)

    def _handle(self, cid, d):
        if self.teach_input:
            return
        if cid == piper.ID_ENABLE and d[1] == 0x02 and not self.enabled and self.enable_at is None:
            self.enable_at = time.monotonic() + self.enable_delay_s
        elif cid == piper.ID_MODE and d[0] == piper.CTRL_CAN and self.enabled and not self.ignore_mode:
            self.speed_pct = d[2]
            if (d[0], d[1]) != (self.ctrl_mode, self.move_mode) and self.mode_at is None:
                self.mode_at = (time.monotonic() + self.mode_delay_s, d[0], d[1])
        elif cid == piper.ID_ESTOP and d[0] == 0x01:
            self.arm_status, self.goal = piper.ARM_ESTOP, None
        elif cid in piper.ID_END_POSE + piper.ID_JOINT_CTRL:  # a target counts once its group is whole
            self._parts[cid] = struct.unpack(">ii", d)
            ids = piper.ID_END_POSE if cid in piper.ID_END_POSE else piper.ID_JOINT_CTRL
            whole = cid == ids[2] and all(i in self._parts for i in ids)
            if whole and ids == piper.ID_END_POSE and self.move_mode == piper.MOVE_P:
                self.goal = self._ik_goal(np.array([self._parts[i] for i in ids]).ravel() / piper.POSE_SCALES)
            elif whole and ids == piper.ID_JOINT_CTRL and self.move_mode == piper.MOVE_J:
                self.goal = np.clip(np.array([self._parts[i] for i in ids]).ravel() / piper.RAD_TO_WIRE,
                                    self._lo, self._hi)
            if cid == ids[2]:
                self._parts.clear()
        elif cid == piper.ID_GRIPPER:
            width = struct.unpack(">i", d[:4])[0] / piper.M_TO_WIRE
            self.gripper_m = min(max(width, 0.0), piper.GRIPPER_OPEN_M)

    def _step(self, now, dt):
        if self.enable_at is not None and now >= self.enable_at:
            self.enabled, self.enable_at = True, None
        if self.mode_at is not None and now >= self.mode_at[0]:
            (_, self.ctrl_mode, self.move_mode), self.mode_at = self.mode_at, None
        if self.enabled and self.ctrl_mode == piper.CTRL_CAN and self.arm_status == 0 and self.goal is not None:
            d, step = self.goal - self.q, piper.MAX_JOINT_SPEED * self.speed_pct / 100 * dt
            if self.move_mode == piper.MOVE_J:  # every joint arrives at once
                d = d * min(1.0, step / max(np.abs(d).max(), 1e-12))
            j1 = self.q[0]
            self.q = np.clip(self.q + np.clip(d, -step, step), self._lo, self._hi)
            self.j1_travel += abs(self.q[0] - j1)
        self.lowest_tip_z = min(self.lowest_tip_z, float(piper.tip_to_flange(self.flange(), -piper.TOOL_M)[2]))

    def _feedback(self, drivers):
        """0x2A1, 0x2A2-0x2A7, 0x2A8 and, if drivers, 0x261-0x266 (24.0 V, 30 C, 28 C, 0 A)."""
        ctrl = piper.CTRL_LINKAGE_TEACH_INPUT if self.teach_input else self.ctrl_mode
        moving = self.goal is not None and np.abs(self.goal - self.q).max() > 1e-3
        status = struct.pack(">6BH", ctrl, self.arm_status, self.move_mode, 0, int(moving), 0, self.err_code)
        gripper = struct.pack(">ihBx", round(self.gripper_m * piper.M_TO_WIRE), 0,
                              piper.ENABLED_BIT | self.gripper_bits)
        out = [piper.Frame(piper.ID_ARM_STATUS, status), *piper.encode_end_pose(self.flange(), piper.ID_END_POSE_FB),
               *piper.encode_joints(self.q), piper.Frame(piper.ID_GRIPPER_FB, gripper)]
        for i, cid in enumerate(piper.ID_DRIVERS if drivers else ()):
            bits = (piper.ENABLED_BIT if self.enabled else 0) | self.driver_bits[i]
            out.append(piper.Frame(cid, struct.pack(">HhbBH", 240, 30, 28, bits, 0)))
        return out


def _piper_ready_q():
    cfg = piper.RunConfig(**_PIPER_CFG)
    return piper.ready_joints(piper.ready_pose_b(cfg), piper.SafetyLimits())


@contextlib.contextmanager
def _piper_sim_arm(limits=None, enable=True, speed=100, rest=False, q=None, **sim_kw):
    """A test arm (at the test ready pose, or at rest) and a connected PiperArm on one memory bus
    (generous feedback timeout: a loaded CI machine stalls threads); everything closed after."""
    bus = _PiperMemoryBus()
    sim = _PiperTestArm(bus.open("sim"), q=None if rest else _piper_ready_q() if q is None else q, **sim_kw).start()
    echoed = []
    arm = piper.PiperArm(bus.open("host"), limits or piper.SafetyLimits(feedback_timeout_s=0.5),
                         echo=echoed.append)
    try:
        arm.connect(timeout_s=2.0)
        if enable:
            arm.enable(timeout_s=2.0)
            arm.enter_can_control(speed)
        yield bus, sim, arm, echoed
    finally:
        arm.close()
        sim.close()


def _piper_hex(frames):
    return [(f.can_id, f.data.hex()) for f in frames]


def _piper_sent(bus, can_id):
    return [f for _, name, f in bus.log if name == "memory:host" and f.can_id == can_id]


# --- codec: byte-exact vectors from the fact sheet


def test_piper_end_pose_vector():
    # X=150.5 mm, Y=-20 mm, Z=300 mm, RX=180 deg, RY=0, RZ=-90.25 deg
    frames = piper.encode_end_pose([0.1505, -0.020, 0.300, math.pi, 0.0, math.radians(-90.25)])
    assert _piper_hex(frames) == [(0x152, "00024be4ffffb1e0"), (0x153, "000493e00002bf20"),
                                  (0x154, "00000000fffe9f76")]


def test_piper_joint_vector():
    q = np.radians([10, -20, 30, -40, 50, -60])  # the feedback the test arm sends, the SDK's layout
    assert _piper_hex(piper.encode_joints(q)) == [(0x2A5, "00002710ffffb1e0"), (0x2A6, "00007530ffff63c0"),
                                                  (0x2A7, "0000c350ffff15a0")]


def test_piper_mode_gripper_enable_stop_vectors():
    assert piper.encode_mode(50) == piper.Frame(0x151, bytes.fromhex("0100320000000000"))
    assert piper.encode_mode(100).data.hex() == "0100640000000000"
    assert piper.encode_mode(0).data.hex() == "0100000000000000"
    assert piper.encode_gripper(0.050, 1.0) == piper.Frame(0x159, bytes.fromhex("0000c35003e80100"))
    assert piper.encode_gripper(0.07, 5.0).data.hex() == "0001117013880100"
    assert piper.encode_gripper(0.01, 0.0).data.hex() == "0000271000000100"
    assert piper.encode_enable() == piper.Frame(0x471, bytes.fromhex("0702000000000000"))
    assert piper.encode_estop() == piper.Frame(0x150, bytes.fromhex("0100000000000000"))
    assert str(piper.encode_mode(50)) == "151#0100320000000000"  # cansend syntax


def test_piper_decode_feedback_vectors():
    # 0x2A1: CAN control, collision, MOVE J, teach off, moving, point 3, J2 over limit + J6 comm error
    s = piper.decode(piper.Frame(0x2A1, bytes.fromhex("0107010001030220")))
    assert (s.ctrl_mode, s.arm_status, s.mode_feed, s.motion_status, s.trajectory_num, s.err_code) == \
        (1, 7, 1, 1, 3, 0x0220)
    assert "collision" in s.describe() and "0x0220" in s.describe()
    # 0x2A3: Z = 300 mm, RX = 180 deg
    p = piper.decode(piper.Frame(0x2A3, bytes.fromhex("000493e00002bf20")))
    assert p.kind == "ee_pose" and p.first == 2 and p.values == pytest.approx((0.3, math.pi))
    # 0x2A8: 50 mm, effort -1 N*m (signed i16 0xFC18), enabled (bit 6) + driver error (bit 5)
    g = piper.decode(piper.Frame(0x2A8, bytes.fromhex("0000c350fc186000")))
    assert (g.width_m, g.effort_nm, g.status_bits) == (pytest.approx(0.05), pytest.approx(-1.0), 0x60)
    # 0x263: motor 3, 24.5 V (245), driver 41 C, motor -5 C (0xFB), enabled + collision, 0.5 A
    m = piper.decode(piper.Frame(0x263, bytes.fromhex("00f50029fb5001f4")))
    assert m == piper.MotorLowSpeed(3, 24.5, 41.0, -5.0, 0x50, 0.5)


def test_piper_feedback_round_trip():
    pose = (0.1234567, -0.2, 0.31, 3.0, -1.2, 0.5)
    half_lsb = [0.5e-6] * 3 + [0.5 / piper.RAD_TO_WIRE] * 3  # rounding error bound: 0.0005 mm, 0.0005 deg
    for p in map(piper.decode, piper.encode_end_pose(pose, piper.ID_END_POSE_FB)):
        for k in range(2):
            assert abs(p.values[k] - pose[p.first + k]) <= half_lsb[p.first + k] + 1e-12
    q = (0.1, 1.5, -2.0, 0.3, -1.0, 2.0)
    for j in map(piper.decode, piper.encode_joints(q)):
        assert j.kind == "joints" and np.abs(np.subtract(j.values, q[j.first:j.first + 2])).max() <= 0.5 / piper.RAD_TO_WIRE
    # the command frames share the feedback layout (the test arm reads them so)
    assert [f.data for f in piper.encode_end_pose(pose)] == [f.data for f in piper.encode_end_pose(pose, piper.ID_END_POSE_FB)]


def test_piper_rounding_and_range_errors():
    # explicit rounding to the nearest 0.001 mm / 0.001 deg, not truncation
    assert piper.encode_end_pose([0.0000006, 0.0000004, 0, 0, 0, 0])[0].data.hex() == "0000000100000000"
    assert piper.encode_joints(np.radians([0.0006, -0.0006, 0, 0, 0, 0]))[0].data.hex() == "00000001ffffffff"
    bad = [lambda: piper.encode_end_pose([1.5, 0, 0, 0, 0, 0]),  # beyond 1 m
           lambda: piper.encode_end_pose([0, 0, 0, math.radians(362), 0, 0]),
           lambda: piper.encode_end_pose([float("nan"), 0, 0, 0, 0, 0]),
           lambda: piper.encode_joints([7.0, 0, 0, 0, 0, 0]),  # more than a turn
           lambda: piper.encode_joints([0, 0, 0, 0, 0]),  # five values
           lambda: piper.encode_gripper(-0.001, 1.0),
           lambda: piper.encode_gripper(0.2, 1.0),
           lambda: piper.encode_gripper(0.05, 5.1),
           lambda: piper.encode_mode(101),
           lambda: piper.encode_mode(-1)]
    for make in bad:
        with pytest.raises(piper.PiperError):
            make()


def test_piper_decode_malformed_and_unknown():
    for frame in (piper.Frame(0x2A1, b"\x00\x01"),  # short
                  piper.Frame(0x2A2, bytes.fromhex("7fffffff00000000")),  # 2147 m: abnormal
                  piper.Frame(0x2A5, bytes.fromhex("0098968000000000"))):  # 10000 deg
        with pytest.raises(piper.PiperError):
            piper.decode(frame)
    for cid in (0x476, 0x2B1, 0x151, 0x251):  # an ack, a shifted ID, our own command, high-speed info: not read
        assert piper.decode(piper.Frame(cid, bytes(8))) is None


def test_piper_doctests_and_geometry():
    assert doctest.testmod(piper).failed == 0
    r = piper.euler_to_matrix(0.3, -0.4, 2.0)
    assert piper.matrix_to_euler(r) == pytest.approx((0.3, -0.4, 2.0))
    assert np.allclose(piper.euler_to_matrix(0.3, -0.4, 2.0), sim_tasks.rpy_to_mat(np.array([0.3, -0.4, 2.0])))
    # the default world frame: world origin 0.35 m in front of the base, world -y (towards the camera) = base +x
    ready = piper.world_to_base([0.0, -0.02, 0.12, 0, 0, 0], math.pi / 2, np.array([0.35, 0, 0]))
    assert ready[:3] == pytest.approx([0.37, 0.0, 0.12])
    flange = piper.tip_to_flange(ready, 0.145)  # gripper pointing down: the flange 145 mm above the fingertip
    assert flange[:3] == pytest.approx([0.37, 0.0, 0.265])
    w = piper.base_to_world(piper.world_to_base([0.05, 0.1, 0.2, 0.1, -0.2, 0.3], 0.7, np.array([0.3, 0.1, 0.02])),
                            0.7, np.array([0.3, 0.1, 0.02]))
    assert w == pytest.approx([0.05, 0.1, 0.2, 0.1, -0.2, 0.3])
    assert piper.wrist_radius(ready, 0.145) == pytest.approx(0.37)


# --- transports


def test_piper_move_j_vectors_agree_with_the_sdk():
    # MotionCtrl_2(0x01, 0x01, 20, 0x00): B0 CAN control, B1 MOVE J, B2 speed, B3 position-velocity
    assert piper.encode_mode(20, piper.MOVE_J) == piper.Frame(0x151, bytes.fromhex("0101140000000000"))
    # JointCtrl(10000, 20000, -30000, 40000, -50000, 60000) (0.001 deg): two big-endian int32 a frame
    q = np.radians([10, 20, -30, 40, -50, 60])
    assert _piper_hex(piper.encode_joints(q, piper.ID_JOINT_CTRL)) == [
        (0x155, "0000271000004e20"), (0x156, "ffff8ad000009c40"), (0x157, "ffff3cb00000ea60")]
    for bad in ([0, -0.1, 0, 0, 0, 0], [0, 0, 0, 0, 1.3, 0]):  # J2 below 0, J5 beyond 70 deg
        with pytest.raises(piper.PiperError, match="beyond its limit"):
            piper.encode_joints(bad, piper.ID_JOINT_CTRL)
    with pytest.raises(piper.PiperError, match="MOVE P"):
        piper.encode_mode(20, 0x02)


def test_piper_kinematics_agree_with_the_sdk():
    # piper_sdk's C_PiperForwardKinematics(dh_is_offset=1).init_pos: the rest pose (all joints 0)
    rest = piper.forward_kinematics(np.zeros(6))
    assert rest[:3] * 1e3 == pytest.approx([56.128, 0.0, 213.266], abs=1e-3)
    assert np.degrees(rest[3:]) == pytest.approx([0.0, 85.0, 0.0], abs=1e-6)
    assert piper.wrist_radius(piper.tip_to_flange(rest, -piper.TOOL_M), piper.TOOL_M) < 0.12  # in the keep-out
    q = np.array([0.3, 1.6, -1.2, 0.2, 0.7, 1.0])
    back, residual = piper.inverse_kinematics(piper.forward_kinematics(q), q + 0.1)
    assert residual < 1e-6 and back == pytest.approx(q, abs=1e-5)
    assert piper.tool_tilt([0.3, 0, 0.1, math.pi, 0, 0]) == pytest.approx(0.0, abs=1e-9)
    assert piper.tool_tilt([0.3, 0, 0.1, 0, 0, 0]) == pytest.approx(math.pi)  # pointing up
    with pytest.raises(piper.PiperError, match="J5 = 79 deg"):  # the default ready point, the arm on the table
        piper.ready_joints(piper.ready_pose_b(piper.RunConfig()), piper.SafetyLimits())


# --- transports


def test_piper_socketcan_interface_checks(tmp_path):
    with pytest.raises(piper.PiperError, match="no network interface"):
        piper.check_can_interface("can9", sysfs_net=str(tmp_path))
    can0 = tmp_path / "can0"
    can0.mkdir()
    (can0 / "type").write_text("280\n")
    (can0 / "flags").write_text("0x80\n")
    with pytest.raises(piper.PiperError, match="is down: `sudo ip link set can0 up type can bitrate 1000000`"):
        piper.check_can_interface("can0", sysfs_net=str(tmp_path))
    (can0 / "flags").write_text("0x1\n")
    piper.check_can_interface("can0", sysfs_net=str(tmp_path))  # fine now


def _piper_fake_can(inbox, sent, fail_send=None, state="ACTIVE"):
    """A stand-in for the python-can module: can.Bus, Message, CanError, BusState."""
    class CanError(Exception):
        def __init__(self, message, error_code=None):
            super().__init__(message)
            self.error_code = error_code

    class Message:
        def __init__(self, arbitration_id=0, data=b"", is_extended_id=False, is_error_frame=False, timestamp=0.0):
            self.arbitration_id, self.data, self.is_extended_id = arbitration_id, data, is_extended_id
            self.is_error_frame, self.is_remote_frame, self.timestamp = is_error_frame, False, timestamp

    class Bus:
        def __init__(self, interface, channel, bitrate):
            assert bitrate == 1_000_000
            self.state = state

        def send(self, msg, timeout=None):
            if fail_send:
                raise CanError(*fail_send)
            sent.append(msg)

        def recv(self, timeout):
            return inbox.pop(0) if inbox else None

        def shutdown(self):
            pass

    return types.SimpleNamespace(Bus=Bus, Message=Message, CanError=CanError,
                                 BusState=types.SimpleNamespace(ERROR="ERROR"))


def test_piper_python_can_bus(monkeypatch):
    monkeypatch.setitem(sys.modules, "can", None)  # not installed: one line that says what to install
    with pytest.raises(piper.PiperError, match=r"`pip install python-can pyserial`"):
        piper.PythonCanBus("slcan", "/dev/ttyACM0")
    sent, inbox = [], []
    fake = _piper_fake_can(inbox, sent)
    monkeypatch.setitem(sys.modules, "can", fake)
    bus = piper.PythonCanBus("pcan", "PCAN_USBBUS1")
    bus.send(piper.encode_estop())
    assert sent[0].arbitration_id == 0x150 and sent[0].data == bytes.fromhex("0100000000000000")
    assert not sent[0].is_extended_id
    inbox += [fake.Message(0x2A8, bytes(8), timestamp=time.time() - 0.2),
              fake.Message(0x2A1, bytes(8), timestamp=time.time() - 5.0),  # a backlog: old stays old
              fake.Message(0x2A1, bytes(8), timestamp=time.time() + 60.0),  # another clock: now
              fake.Message(0x004, bytes(8), is_error_frame=True)]  # an error frame that is not bus-off
    frame, t = bus.recv(0.1)
    assert frame == piper.Frame(0x2A8, bytes(8)) and time.monotonic() - t == pytest.approx(0.2, abs=0.05)
    assert time.monotonic() - bus.recv(0.1)[1] == pytest.approx(5.0, abs=0.05)
    assert time.monotonic() - bus.recv(0.1)[1] == pytest.approx(0.0, abs=0.05)
    assert bus.recv(0.1) is None and bus.recv(0.1) is None
    inbox.append(fake.Message(0x040, bytes(8), is_error_frame=True))  # CAN_ERR_BUSOFF
    with pytest.raises(piper.BusError, match="bus off"):
        bus.recv(0.1)
    bus._bus.state = "ERROR"  # an adapter that reports its state
    with pytest.raises(piper.BusError, match="bus off"):
        bus.recv(0.1)
    bus.close()
    down = _piper_fake_can([], [], fail_send=("Failed to transmit: Network is down", errno.ENETDOWN))
    monkeypatch.setitem(sys.modules, "can", down)
    with pytest.raises(piper.BusError, match="Network is down: the link is down, `sudo ip link set PCAN"):
        piper.PythonCanBus("pcan", "PCAN_USBBUS1").send(piper.encode_estop())


def test_piper_memory_bus_does_not_echo():
    bus = _PiperMemoryBus()
    a, b = bus.open("a"), bus.open("b")
    a.send(piper.encode_estop())
    assert b.recv(0.5)[0] == piper.encode_estop() and a.recv(0) is None


# --- the test arm through PiperArm


def test_piper_enable_mode_confirmation_and_hold():
    with _piper_sim_arm(enable=False) as (bus, sim, arm, _):
        with pytest.raises(piper.SafetyError, match="not all reported enabled"):
            arm.enter_can_control(50)
        arm.enable(timeout_s=2.0)
        sim.ignore_mode = True  # the arm never leaves standby: the switch must not be taken on trust
        with pytest.raises(piper.PiperError, match="did not confirm CAN control.*standby"):
            arm.enter_can_control(50, timeout_s=0.3)
        sim.ignore_mode = False
        arm.enter_can_control(100)
        assert arm.state().status.ctrl_mode == piper.CTRL_CAN
        assert not _piper_sent(bus, 0x159)  # enabling leaves the gripper alone (it may hold an object)
        tip = arm.tip()
        arm.move_to_pose(tip + np.array([0.01, -0.01, 0.005, 0, 0, 0]))
        assert _piper_wait(lambda: np.abs(arm.tip()[:3] - tip[:3] - [0.01, -0.01, 0.005]).max() < 5e-4)
        arm.stop()  # hold: the measured pose goes out as the target, then moves are refused
        with pytest.raises(piper.SafetyError, match="holding"):
            arm.move_to_pose(tip)
    with _piper_sim_arm(enable=False, enable_delay_s=60.0) as (_, sim, arm, _e):
        with pytest.raises(piper.PiperError, match="did not report enabled"):
            arm.enable(timeout_s=0.2)


def test_piper_refuses_error_state_master_foreign_commander_and_joint_limits():
    with _piper_sim_arm() as (bus, sim, arm, _):
        tip = arm.tip()
        sim.arm_status = 0x07
        assert _piper_wait(lambda: arm.state().status.arm_status == 0x07)
        with pytest.raises(piper.SafetyError, match="collision"):
            arm.move_to_pose(tip)
        sim.arm_status = piper.ARM_NORMAL
        sim.teach_input = True
        assert _piper_wait(lambda: arm.state().status.ctrl_mode == piper.CTRL_LINKAGE_TEACH_INPUT)
        with pytest.raises(piper.SafetyError, match="teach-input"):
            arm.move_to_pose(tip)
        sim.teach_input = False
        assert _piper_wait(lambda: arm.state().status.ctrl_mode == piper.CTRL_CAN)
        arm.move_to_pose(tip)  # fine again
        bus.open("master").send(piper.Frame(0x155, bytes(8)))  # a teach arm sends joint targets
        assert _piper_wait(lambda: arm.state().counts["foreign_commands"] == 1)
        with pytest.raises(piper.SafetyError, match="another node"):
            arm.move_to_pose(tip)


def test_piper_every_fault_bit_holds_with_one_line():
    # 0x2A1 err_code: J2 over its angle limit (bit 9), J6 communication (bit 5); drivers' 0x261-0x266
    # collision (bit 4), driver error (5), stall (7); the gripper's driver error (0x2A8 bit 5)
    faults = [("err_code", 1 << 9, "0x0200"), ("err_code", 1 << 5, "0x0020"),
              ("driver_bits", 1 << 4, "J3's driver reports collision protection"),
              ("driver_bits", 1 << 5, "J3's driver reports driver error"),
              ("driver_bits", 1 << 7, "J3's driver reports stall protection"),
              ("gripper_bits", 1 << 5, "the gripper reports driver error")]
    for name, bits, message in faults:
        with _piper_sim_arm(limits=piper.SafetyLimits(feedback_timeout_s=0.5, policy_timeout_s=30)) as (bus, sim, arm, _):
            arm.move_to_pose(arm.tip())
            if name == "driver_bits":
                sim.driver_bits[2] = bits
            else:
                setattr(sim, name, bits)
            assert _piper_wait(lambda: arm.hold_reason, 2.0), name
            assert message in arm.hold_reason and "\n" not in arm.hold_reason
            with pytest.raises(piper.SafetyError, match="holding"):
                arm.move_to_pose(arm.tip())
    assert "J2 over limit" in piper.decode(piper.Frame(0x2A1, bytes.fromhex("0100000000000200"))).describe()


def test_piper_limit_target_box_lead_and_keepout():
    lim = piper.SafetyLimits(box_min_m=(0.1, -0.2, 0.05), box_max_m=(0.4, 0.2, 0.3), max_lead_m=0.03, keepout_m=0.12)
    down = [math.pi, 0.0, 0.0]  # gripper pointing down
    measured = np.array([0.3, 0.0, 0.06, *down])
    out, notes = piper.limit_target([0.3, 0.0, 0.0, *down], measured, None, lim)  # pushes into the table
    assert out[2] == pytest.approx(0.05) and "outside the box" in notes[0]
    out, notes = piper.limit_target([0.2, 0.0, 0.06, *down], measured, None, lim)  # 10 cm ahead of the arm
    assert out[0] == pytest.approx(0.27) and "lead" in notes[0]
    tilted = [math.pi, 0.5, 0.0]
    out, notes = piper.limit_target([0.3, 0.0, 0.06, *tilted], measured, None, lim)
    assert out[4] == pytest.approx(0.2) and "angle lead" in notes[0]
    near_axis = np.array([0.11, 0.0, 0.2, *down])  # in the box, but the wrist 0.11 m from the base axis
    outside = np.array([0.135, 0.0, 0.2, *down])  # 25 mm away, the wrist just outside the keep-out
    out, notes = piper.limit_target(near_axis, outside, outside, lim)
    assert out == pytest.approx(outside) and "keep-out" in notes[0]
    for previous in (None, measured):  # none to keep, or one beyond max_lead of the measured pose
        with pytest.raises(piper.SafetyError, match="keep-out"):
            piper.limit_target(near_axis, outside, previous, lim)
    out, notes = piper.limit_target(measured, measured, None, lim)
    assert out == pytest.approx(measured) and notes == []
    with pytest.raises(piper.PiperError, match="empty"):
        piper.SafetyLimits(box_min_m=(0.5, 0, 0), box_max_m=(0.1, 1, 1))


def test_piper_limit_target_clips_to_the_box_before_the_lead():
    lim = piper.SafetyLimits(box_min_m=(0.1, -0.2, 0.05), box_max_m=(0.4, 0.2, 0.3), max_lead_m=0.03)
    down = [math.pi, 0.0, 0.0]
    sagged = np.array([0.3, 0.0, 0.045, *down])  # 5 mm below the floor: back into the box, near it
    out, _ = piper.limit_target(sagged, sagged, None, lim)
    assert out[2] == pytest.approx(0.05) and np.linalg.norm(out[:3] - sagged[:3]) <= 0.03
    below = np.array([0.3, 0.0, -0.05, *down])  # 0.1 m below the floor: no target within max_lead
    with pytest.raises(piper.SafetyError, match="outside the box: run `python piper.py ready`"):
        piper.limit_target(below, below, None, lim)
    measured = np.array([0.39, 0.0, 0.06, *down])  # inside, the target far outside: clipped, then led
    out, _ = piper.limit_target([0.6, 0.15, 0.06, *down], measured, None, lim)
    assert np.linalg.norm(out[:3] - measured[:3]) == pytest.approx(0.03) and out[0] <= 0.4


def test_piper_limit_target_tilt_cone_and_flange_in_the_box():
    lim = piper.SafetyLimits(box_min_m=(0.1, -0.2, 0.01), box_max_m=(0.4, 0.2, 0.3), max_lead_rad=4.0,
                             max_tilt_rad=math.radians(30))
    down = np.array([0.3, 0.0, 0.02, math.pi, 0.0, 0.0])
    up = np.array([0.3, 0.0, 0.02, 0.0, 0.0, 0.0])  # the tool pointing up: the flange 0.125 m under the table
    assert piper.tip_to_flange(up, piper.TOOL_M)[2] == pytest.approx(-0.125)
    out, notes = piper.limit_target(up, down, None, lim)
    assert out[3:] == pytest.approx(down[3:]) and "measured angles kept" in notes[-1]
    tilted = np.array([0.3, 0.0, 0.1, math.pi, math.radians(20), 0.0])  # inside the cone: taken
    assert piper.limit_target(tilted, tilted, None, lim)[1] == []
    edge = np.array([0.39, 0.0, 0.1, math.pi, math.radians(25), 0.0])  # tip in the box, flange 0.061 m past x = 0.4
    with pytest.raises(piper.SafetyError, match="flange would leave the box"):
        piper.limit_target(edge, edge, None, lim)


def test_piper_ctrl_c_never_cuts_a_frame_group():
    class _PiperInterruptingPort(_PiperMemoryPort):
        def send(self, frame):
            if frame.can_id == 0x153:  # Ctrl-C arrives mid-pose
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.01)
            super().send(frame)

    bus = _PiperMemoryBus()
    sim = _PiperTestArm(bus.open("sim"), q=_piper_ready_q()).start()
    host = _PiperInterruptingPort(bus, "host")
    bus.ports.append(host)
    arm = piper.PiperArm(host)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # a background job ignores it
    try:
        arm.connect()
        arm.enable()
        arm.enter_can_control(50)
        with pytest.raises(KeyboardInterrupt):
            arm.move_to_pose(arm.tip())
        ids = [f.can_id for _, name, f in bus.log if name == "memory:host"]
        assert ids[-4:] == [0x151, 0x152, 0x153, 0x154]  # the whole group went out first
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back
    finally:
        signal.signal(signal.SIGINT, before)
        arm.close()
        sim.close()


def test_piper_old_feedback_is_stale_whatever_its_stamp():
    bus = _PiperMemoryBus()
    arm = piper.PiperArm(bus.open("host"), piper.SafetyLimits(feedback_timeout_s=0.25))
    old = time.monotonic() - 1.5  # a backlog: the frames are 1.5 s old when they are read
    for f in [piper.Frame(0x2A1, bytes.fromhex("0100000000000000")),
              *piper.encode_end_pose([0.3, 0, 0.2, math.pi, 0, 0], piper.ID_END_POSE_FB),
              *piper.encode_joints(_piper_ready_q())]:
        arm._ingest(f, old)
    with pytest.raises(piper.SafetyError, match=r"stale \(1\.5"):
        arm._check_ready()
    assert time.monotonic() - piper._wall_to_monotonic(time.time() - 1.5) == pytest.approx(1.5, abs=0.05)


def test_piper_bus_errors_hold_and_exit_with_one_line(monkeypatch, capsys):
    class _PiperDownPort(_PiperMemoryPort):
        fail_after = 12  # frames, then the link goes down (an unplugged adapter: ENETDOWN)

        def send(self, frame):
            self.fail_after -= 1
            if self.fail_after < 0:
                raise piper.BusError("socketcan can0: Failed to transmit: Network is down: the link is down")
            super().send(frame)

    bus = _PiperMemoryBus()
    sim = _PiperTestArm(bus.open("sim")).start()  # at rest: `ready` streams a MOVE J
    host = _PiperDownPort(bus, "host")
    bus.ports.append(host)
    monkeypatch.setattr(piper, "open_bus", lambda args: host)
    try:
        rc = piper.main(["ready", "--workspace", "0.15", "0.55", "-0.22", "0.22", "0.005", "0.30", *_PIPER_READY])
    finally:
        sim.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("error: ") and "Network is down" in err[-1]
    assert not any("Traceback" in line for line in err)
    # the reader side: a bus that fails under the reader holds the arm with the bus's own words
    with _piper_sim_arm(limits=piper.SafetyLimits(feedback_timeout_s=0.5, policy_timeout_s=30)) as (bus, sim, arm, _):
        arm.move_to_pose(arm.tip())
        def recv(timeout_s):
            raise piper.BusError("pcan PCAN_USBBUS1: bus off: check the wiring, termination and bitrate")
        arm.transport.recv = recv
        assert _piper_wait(lambda: arm.hold_reason, 2.0) and "bus off" in arm.hold_reason


def test_piper_frozen_camera_holds():
    class _PiperFakeCapture:
        def __init__(self, frames):
            self.frames = frames

        def read(self):
            return True, self.frames.pop(0) if len(self.frames) > 1 else self.frames[0]

    rng = np.random.default_rng(0)
    live = piper.Camera(None, 8, 6, frozen_after=3)
    live._cap = _PiperFakeCapture([rng.integers(0, 255, (6, 8, 3), dtype=np.uint8) for _ in range(10)])
    for _ in range(9):
        live.read()  # noise changes every frame: never frozen
    frozen = piper.Camera(None, 8, 6, frozen_after=3)
    frozen._cap = _PiperFakeCapture([np.full((6, 8, 3), 7, np.uint8)])
    frozen.read(), frozen.read(), frozen.read()
    with pytest.raises(piper.SafetyError, match="repeated one frame 3 times"):
        frozen.read()
    assert piper.Camera(None).read().shape == (480, 640, 3)  # a dry run's black frames never trip it


def test_piper_rate_limit():
    with _piper_sim_arm() as (bus, sim, arm, _):
        for _ in range(5):
            arm.move_to_pose(arm.tip(), period_s=1 / 20.0)
        times = [t for t, name, f in bus.log if name == "memory:host" and f.can_id == 0x152][-5:]
        assert min(np.diff(times)) >= 1 / 20.0  # spacing is measured send to send


def test_piper_watchdog_policy_stall_holds_measured_pose():
    with _piper_sim_arm(limits=piper.SafetyLimits(policy_timeout_s=0.2, feedback_timeout_s=0.5)) as (bus, sim, arm, _):
        tip = arm.tip()
        arm.move_to_pose(tip + np.array([0.01, 0, 0, 0, 0, 0]))
        assert _piper_wait(lambda: arm.hold_reason, 2.0) and "no command" in arm.hold_reason
        # the hold is a second pose group (sent just after hold_reason is set): the measured pose
        assert _piper_wait(lambda: len(_piper_sent(bus, 0x152)) == 2, 2.0)
        xy = [piper.Frame(0x2A2, f.data) for f in _piper_sent(bus, 0x152)]
        assert piper.decode(xy[1]).values == pytest.approx(tuple(arm.state().ee_pose[:2]), abs=1e-3)
        with pytest.raises(piper.SafetyError, match="holding"):
            arm.move_to_pose(tip)


def test_piper_watchdog_stale_feedback_sends_nothing_blind():
    with _piper_sim_arm(limits=piper.SafetyLimits(feedback_timeout_s=0.2, policy_timeout_s=5.0)) as (bus, sim, arm, _):
        arm.move_to_pose(arm.tip())
        n_sent = sum(1 for _, name, _f in bus.log if name == "memory:host")
        sim.mute = True
        assert _piper_wait(lambda: arm.hold_reason, 2.0) and "stale" in arm.hold_reason
        assert sum(1 for _, name, _f in bus.log if name == "memory:host") == n_sent


def test_piper_reader_survives_malformed_frames():
    with _piper_sim_arm(enable=False) as (bus, sim, arm, _):
        noise = bus.open("noise")
        for frame in (piper.Frame(0x2A1, b"\x00"), piper.Frame(0x2A5, bytes.fromhex("7fffffff00000000")),
                      piper.Frame(0x2A8, b""), piper.Frame(0x123, bytes(8)), piper.Frame(0x2B1, bytes(8))):
            noise.send(frame)
        assert _piper_wait(lambda: arm.state().counts["malformed"] == 3 and arm.state().counts["unknown"] == 2)
        n = arm.state().counts["decoded"]
        assert _piper_wait(lambda: arm.state().counts["decoded"] > n + 20)  # still reading
        assert all(t.is_alive() for t in arm._threads)
    bus = _PiperMemoryBus()
    arm = piper.PiperArm(bus.open("host"))
    try:
        with pytest.raises(piper.PiperError, match="power.*1000000.*0x470"):
            arm.connect(timeout_s=0.2)
    finally:
        arm.close()


# --- the control loop: each guard against a policy that would break it


class _PiperPolicy:
    """A fixed action every step; records the observations."""
    image_size, control_hz = 32, 20

    def __init__(self, action):
        self.action, self.obs = np.asarray(action, dtype=np.float32), []

    def act(self, obs, instruction):
        self.obs.append(obs)
        return self.action


def _piper_run(action, steps=10, cfg=None, limits=None, **sim_kw):
    """run_policy on the test arm; returns (policy, sim, arm, bus, steps done or the exception)."""
    policy = _PiperPolicy(action)
    with _piper_sim_arm(limits=limits, enable=False, **sim_kw) as (bus, sim, arm, _):
        try:
            done = piper.run_policy(arm, policy, "pick up the cup", piper.Camera(None), piper.Camera(None),
                                    cfg or piper.RunConfig(**_PIPER_CFG), max_steps=steps, echo=lambda *a: None)
        except piper.PiperError as e:
            done = e
        time.sleep(0.1)  # let the test arm settle on the last target
        return policy, sim, arm, bus, done


def _piper_tip_w(sim, cfg):
    tip = piper.tip_to_flange(sim.flange(), -piper.TOOL_M)
    return piper.base_to_world(tip, cfg.world_yaw_rad, np.asarray(cfg.world_origin_m))


def test_piper_run_observation_contract_and_gripper():
    policy, sim, arm, bus, done = _piper_run([0.0, 0.0, 0.0, 0, 0, 0, 1.0], steps=3)
    assert done == 3 and arm.hold_reason == "stop() called"
    o = policy.obs[0]
    assert o["third"].shape == (32, 32, 3) and o["third"].dtype == np.uint8 and o["wrist"].shape == (32, 32, 3)
    assert o["ee_pose"].dtype == np.float32 and o["gripper"].shape == () and o["gripper"].dtype == np.float32
    # the ee_pose is the fingertip in the simulator's frame, gripper down (rpy 0), at the ready point
    assert o["ee_pose"] == pytest.approx([*_PIPER_CFG["ready_w"], 0, 0, 0], abs=1e-4)
    assert [piper.encode_gripper(0.0, 1.0)] == _piper_sent(bus, 0x159)[-1:]  # grip > 0 closes, as in the simulator


def test_piper_guard_policy_pushing_down_stops_the_fingertip_at_the_box():
    cfg = piper.RunConfig(max_speed_m_s=0.5, **_PIPER_CFG)
    lim = piper.SafetyLimits(feedback_timeout_s=0.5, max_joint_rate=piper.joint_rate_bound(0.5, 0.0, 0.12))
    policy, sim, arm, bus, done = _piper_run([0.0, 0.0, -0.025, 0, 0, 0, -1], steps=10, cfg=cfg, limits=lim)
    assert done == 10 and "outside the box" in arm.last_clip
    assert sim.lowest_tip_z >= piper.SIM_BOX_B[4] - 1e-3  # the fingertip itself, not the flange, stays above


def test_piper_guard_rotation_outputs_are_ignored_unless_freed():
    rot = [0.0, 0.0, 0.0, 0.1, 0.1, 0.1, -1]
    _, sim, arm, _, done = _piper_run(rot, steps=5)
    start = piper.tip_to_flange(piper.ready_pose_b(piper.RunConfig(**_PIPER_CFG)), piper.TOOL_M)
    assert np.abs(piper.wrap_angle(sim.flange()[3:] - start[3:])).max() < 1e-3  # orientation locked
    cfg = piper.RunConfig(free_rotation=True, max_rot_speed=0.2, **_PIPER_CFG)
    _, sim, arm, _, done = _piper_run(rot, steps=5, cfg=cfg)
    turned = np.abs(piper.wrap_angle(sim.flange()[3:] - start[3:])).max()
    assert 0.01 < turned <= 5 * 0.2 / 20 * math.sqrt(3) + 1e-3  # capped at 0.2 rad/s


def test_piper_guard_a_rate_change_cannot_speed_the_arm_up():
    moved = {}
    for rate in (10.0, 40.0):
        steps = int(rate * 0.3)  # 0.3 s at each rate, the policy pushing as hard as it can
        cfg = piper.RunConfig(rate_hz=rate, max_speed_m_s=0.1, **_PIPER_CFG)
        policy, sim, arm, bus, done = _piper_run([0.0, 0.025, 0.0, 0, 0, 0, -1], steps=steps, cfg=cfg)
        # where the test arm settled, not the last observation: feedback may lag on a busy CPU
        moved[rate] = abs(float(_piper_tip_w(sim, cfg)[1] - policy.obs[0]["ee_pose"][1]))
    assert moved[10.0] == pytest.approx(moved[40.0], abs=0.003) and moved[40.0] <= 0.1 * 0.3 + 1e-3


def test_piper_guard_held_target_does_not_drift_with_a_steady_tracking_error():
    policy, sim, arm, bus, done = _piper_run(np.zeros(7), steps=10, sag_m=0.004)  # the arm settles 4 mm low
    z = [piper.decode(piper.Frame(0x2A3, f.data)).values[0] for f in _piper_sent(bus, 0x153)]
    assert np.ptp(z[:-1]) < 1e-5  # every command the same (the last group is the hold at the measured pose)
    assert policy.obs[-1]["ee_pose"][2] == pytest.approx(_PIPER_CFG["ready_w"][2] - 0.004, abs=1e-3)


def test_piper_guard_sweep_across_the_base_axis():
    # the box reaches past the base axis; the policy sweeps the fingertip straight towards and across it
    lim = piper.SafetyLimits(box_min_m=(-0.5, -0.5, 0.01), box_max_m=(0.6, 0.5, 0.4), feedback_timeout_s=0.5)
    sweep = [0.0, 0.025, 0.0, 0, 0, 0, -1]  # world +y = base -x, towards the base, passing it 4 cm aside
    # low, so that J5 stays in range; on the side where J6 (yaw held) turns away from its limit
    cfg = piper.RunConfig(max_speed_m_s=0.3, ready_w=(-0.04, 0.05, 0.02), speed_pct=100)
    q = piper.ready_joints(piper.ready_pose_b(cfg), lim)
    policy, sim, arm, bus, done = _piper_run(sweep, steps=30, cfg=cfg, limits=lim, q=q)
    assert done == 30 and "keep-out" in arm.last_clip and sim.j1_travel < math.radians(20)  # stopped outside, J1 calm
    lim.keepout_m = 0.0  # without the keep-out the arm's IK turns J1 round, and the joint-rate guard holds
    policy, sim, arm, bus, done = _piper_run(sweep, steps=60, cfg=cfg, limits=lim, q=q)
    assert isinstance(done, piper.SafetyError) and "turns at" in str(done), done  # J1, or J6 with it
    assert abs(sim.q[0]) < math.radians(90)  # held early in the swing, not at its end


def test_piper_guard_joint_rate_catches_a_j1_swing_at_the_arm_speed():
    # a 180-degree J1 swing at 3 rad/s moves ~0.9 deg between 5 ms frames: no single frame jumps,
    # but over 50 ms J1 turns at 3 rad/s, more than the 1.9 rad/s a 0.15 m/s fingertip can need
    lim = piper.SafetyLimits(feedback_timeout_s=0.5, policy_timeout_s=30,
                             max_joint_rate=piper.joint_rate_bound(0.15, 0.0, 0.12))
    with _piper_sim_arm(limits=lim) as (bus, sim, arm, _):
        arm.move_to_pose(arm.tip())
        time.sleep(0.1)
        assert not arm.hold_reason
        sim.goal = sim.q + [math.pi, 0, 0, 0, 0, 0]  # the arm's IK took the other J1 branch
        assert _piper_wait(lambda: arm.hold_reason, 2.0) and "J1 turns at" in arm.hold_reason
        steps = np.abs(np.diff([q[0] for _, q in arm.state().joint_history]))
        assert steps.max() < math.radians(3)  # no frame-to-frame jump a per-frame guard could see
        assert abs(sim.q[0] - _piper_ready_q()[0]) < math.radians(60)  # caught within the first 60 deg


def test_piper_guard_joint_near_its_limit_holds():
    lim = piper.SafetyLimits(feedback_timeout_s=0.5, policy_timeout_s=30)
    with _piper_sim_arm(limits=lim) as (bus, sim, arm, _):
        arm.move_to_pose(arm.tip())
        time.sleep(0.1)  # the arm has taken the target
        sim.speed_pct, sim.goal = 10, np.r_[sim.q[:4], math.radians(69.5), sim.q[5]]  # J5 slowly to 69.5 deg
        assert _piper_wait(lambda: arm.hold_reason, 4.0)
        assert "J5 reads 6" in arm.hold_reason and "at or beyond its limit [-70, 70]" in arm.hold_reason


def test_piper_ready_from_the_rest_pose_moves_j_then_cartesian():
    with _piper_sim_arm(enable=False, rest=True) as (bus, sim, arm, echoed):
        assert np.all(sim.q == 0) and arm.tip()[0] == pytest.approx(0.2006, abs=1e-3)  # the power-on pose
        cfg = piper.RunConfig(**_PIPER_CFG)
        piper.go_ready(arm, cfg, speed_m_s=0.1, echo=echoed.append)
        assert piper.at_pose(arm, piper.ready_pose_b(cfg)) and "confirmed" in echoed[-1]
        modes = [f.data[:3].hex() for f in _piper_sent(bus, 0x151)]
        assert modes[0] == "010114" and modes[-1] == "010064"  # MOVE J at 20 %, then MOVE P
        assert _piper_sent(bus, 0x155) and _piper_sent(bus, 0x157) and _piper_sent(bus, 0x152)
        assert sim.lowest_tip_z > 0.005  # the joint-space path stayed above the box floor


def test_piper_guard_start_outside_the_ready_pose_is_refused_then_ready_moves_there():
    q_far = piper.ready_joints([0.25, 0.12, 0.05, math.pi, 0, math.pi / 2], piper.SafetyLimits())
    _, sim, arm, bus, done = _piper_run(np.zeros(7), steps=3, q=q_far)
    assert isinstance(done, piper.PiperError) and "ready" in str(done) and not _piper_sent(bus, 0x152)
    with _piper_sim_arm(enable=False, q=q_far) as (bus, sim, arm, echoed):
        cfg = piper.RunConfig(**_PIPER_CFG)
        piper.go_ready(arm, cfg, speed_m_s=0.3, echo=echoed.append)
        assert piper.at_pose(arm, piper.ready_pose_b(cfg)) and "confirmed" in echoed[-1]
        assert not _piper_sent(bus, 0x155)  # already where a straight line can start: no MOVE J


def test_piper_guard_stale_feed_during_a_run_holds():
    policy = _PiperPolicy(np.zeros(7))
    with _piper_sim_arm(enable=False, limits=piper.SafetyLimits(feedback_timeout_s=0.2)) as (bus, sim, arm, _):
        threading.Timer(0.3, lambda: setattr(sim, "mute", True)).start()
        with pytest.raises(piper.SafetyError, match="stale"):
            piper.run_policy(arm, policy, "", piper.Camera(None), piper.Camera(None), piper.RunConfig(**_PIPER_CFG),
                             echo=lambda *a: None)
        assert arm.hold_reason  # held, whichever of the check or the watchdog saw it first


def test_piper_step_target_caps():
    t, w = piper.step_target(np.zeros(6), [0.1, 0.1, 0.0, 0.3, 0, 0, -1], 20.0, 0.2, 0.5, free_rotation=False)
    assert np.linalg.norm(t[:3]) == pytest.approx(0.01) and np.all(t[3:] == 0) and w == piper.GRIPPER_OPEN_M
    t, w = piper.step_target(np.zeros(6), [0, 0, 0, 0.3, -0.3, 0, 0.5], 10.0, 0.2, 0.5, free_rotation=True)
    assert t[3:] == pytest.approx([0.05, -0.05, 0]) and w == 0.0
    with pytest.raises(piper.SafetyError, match="7 finite"):
        piper.step_target(np.zeros(6), [np.inf] * 7, 20.0, 0.2, 0.5, False)


# --- policy glue and CLI


def test_piper_load_policy_errors(monkeypatch):
    monkeypatch.setitem(sys.modules, "acvla", types.ModuleType("acvla"))
    with pytest.raises(piper.PiperError, match="load_policy"):
        piper.load_policy("ckpt.pt")
    assert isinstance(piper.load_policy("demo"), piper.DemoPolicy) and piper.DemoPolicy.control_hz == 20
    img = piper.square_resize(np.arange(480 * 640 * 3, dtype=np.uint32).reshape(480, 640, 3).astype(np.uint8), 64)
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8


def _piper_cli(*args):
    return subprocess.run([sys.executable, "piper.py", *args], cwd=_PIPER_DIR, capture_output=True, text=True, timeout=60)


def test_piper_cli_dry_run_and_refusals():
    out = _piper_cli("--help")
    assert out.returncode == 0 and all(c in out.stdout for c in ("status", "ready", "run", "estop"))
    out = _piper_cli("run", "--dry-run", "--ckpt", "demo", "--steps", "2", *_PIPER_READY)
    assert out.returncode == 0, out.stderr
    assert "dry-run  471#0702000000000000" in out.stdout and "dry-run  151#0101140000000000" in out.stdout
    assert "dry-run  155#" in out.stdout and "dry-run  152#" in out.stdout and "20 Hz" in out.stdout
    out = _piper_cli("run", "--dry-run", "--ckpt", "demo", "--steps", "1", "--rate", "10", *_PIPER_READY)
    assert out.returncode == 0 and out.stderr.count("not the 20 Hz the policy was trained at") == 1
    for args, message in ((("--rate", "0"), "--rate must be in"), (("--rate", "-1"), "--rate must be in"),
                          (("--steps", "-3"), "--steps must be"), (("--rate", "60"), "--rate must be in")):
        out = _piper_cli("run", "--dry-run", "--ckpt", "demo", *args)
        assert out.returncode == 2 and message in out.stderr and len(out.stderr.strip().splitlines()) == 1
    out = _piper_cli("run", "--channel", "piper-test-none0", "--ckpt", "demo")  # a real run without a box
    assert out.returncode == 2 and "needs --workspace" in out.stderr
    box = ("--workspace", "0.15", "0.55", "-0.2", "0.2", "-0.05", "0.3")  # reaches 5 cm below the table
    out = _piper_cli("ready", "--channel", "piper-test-none0", *box)
    assert out.returncode == 2 and "below the table plane" in out.stderr
    out = _piper_cli("status", "--channel", "piper-test-none0")  # python-can missing, or no such link
    assert out.returncode == 2 and ("pip install python-can" in out.stderr or "no network interface" in out.stderr)
    assert len(out.stderr.strip().splitlines()) == 1
    out = _piper_cli("ready", "--dry-run")  # the default ready point, 0.12 m above the table the arm stands on
    assert out.returncode == 2 and "needs J5 = 79 deg" in out.stderr
    out = _piper_cli("estop", "--dry-run")
    assert out.returncode == 0 and "150#0100000000000000" in out.stdout


def test_piper_cli_ctrl_c_holds_and_exits_130(tmp_path):
    log_path = tmp_path / "run.log"
    with open(log_path, "w") as log_file:
        proc = subprocess.Popen([sys.executable, "piper.py", "run", "--dry-run", "--ckpt", "demo", *_PIPER_READY],
                                cwd=_PIPER_DIR, stdout=log_file, stderr=subprocess.STDOUT,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            assert _piper_wait(lambda: "step     1" in log_path.read_text(), 30.0), log_path.read_text()
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=10) == 130
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=5)
    out = log_path.read_text()
    assert "holding: stop() called" in out and "interrupted: the arm holds" in out
