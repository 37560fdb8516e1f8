"""Tests of the experiments: Table 2's machinery, the views, the probe, the swap, the pictures,
the aligner's score, the speed benchmark. From the repository root:

    python -m pytest -q experiments/test_experiments.py
"""
import json
import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest

import acvla
import sim_tasks
from acvla import PolicyConfig
from experiments import ablate, align_score, bench, paired, pictures, probe, swap, table2, views
from test_acvla import _data_expert_demos, _noise, _train_cfg, _train_demos  # noqa: F401


def test_bench_runs(_train_demos):
    r = bench.bench_model(PolicyConfig.tiny(), batch=4, iters=2)
    assert set(r) == {"params", "ms_per_chunk", "train_samples_per_s"}
    assert r["params"] > 0 and r["ms_per_chunk"] > 0 and r["train_samples_per_s"] > 0
    cfg = _train_cfg(_train_demos, "unused")
    ds = acvla.prepare_dataset(cfg, acvla.RuleDecomposer(), log=lambda *_: None)
    p = bench.profile_train_step(cfg.policy_config(200, 24), ds, batch=4, iters=1)
    assert {"third CNN", "trunk", "DiT head", "backward", "optimiser", "EMA"} <= set(p)
    assert 0 < p["third CNN"] < p["forward (all)"]


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads children from /proc")
@pytest.mark.parametrize("how", ["interrupt", "a worker killed"])
def test_ablate_jobs_stopped_leaves_no_worker_running(_train_demos, tmp_path, how):
    """`ablate --jobs 2` told to stop (an interrupt to it alone) or losing a worker (kill -9,
    as the out-of-memory killer does): the other workers save their step and end, the parent
    exits with one line, nothing hangs."""
    args = ["--tiny", "--demos", str(_train_demos), "--steps", "100000", "--rows",
            "raw,raw+sub", "--jobs", "2", "--root", str(tmp_path), "--results", str(tmp_path)]
    code = (f"import acvla, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            f"acvla.TINY.update(demos_per_task=1, log_every=5); import experiments.ablate as a; "
            f"sys.exit(a.main({args!r}))")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline, started = time.time() + 120, set()
    while time.time() < deadline and len(started) < 2:
        line = p.stdout.readline()                    # "[raw seed 0] step 5/100000 ..."
        if not line:
            break
        if " step " in line:
            started.add(line.split("]")[0])
    children = [int(c) for c in Path(f"/proc/{p.pid}/task/{p.pid}/children").read_text().split()]
    workers = [c for c in children if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]

    def running(pid):
        stat = Path(f"/proc/{pid}/stat")
        return stat.exists() and stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"
    try:
        if how == "interrupt":
            p.send_signal(signal.SIGINT)              # to the parent alone, as `kill -INT PID`
        else:
            os.kill(workers[0], signal.SIGKILL)
        stdout, stderr = p.communicate(timeout=60)
        assert len(started) == 2 and len(workers) == 2 and "Traceback" not in stderr, stderr[-2000:]
        want = (130, "interrupted") if how == "interrupt" else (1, "error: a worker process died")
        assert p.returncode == want[0] and stderr.strip().splitlines()[-1].startswith(want[1])
        while time.time() < deadline and any(map(running, children)):
            time.sleep(0.1)
        assert not any(map(running, children))
    finally:                                          # a failure leaves nothing training
        for pid in [p.pid, *children]:
            if running(pid):
                os.kill(pid, signal.SIGKILL)
    saved = [(tmp_path / row / "seed0" / "checkpoint.pt").exists() for row in ("raw", "raw+sub")]
    assert sum(saved) == (2 if how == "interrupt" else 1)     # the killed one had not saved yet
    for row in [r for r, ok in zip(("raw", "raw+sub"), saved) if ok]:
        assert acvla.load_checkpoint(tmp_path / row / "seed0" / "checkpoint.pt")["step"] >= 5


def test_interval95_wilson_and_student_t():
    lo, hi = ablate.interval95([0.5], episodes=100)           # Wilson, the textbook case
    assert abs(lo - 0.4038) < 1e-3 and abs(hi - 0.5962) < 1e-3
    lo, hi = ablate.interval95([0.0], episodes=10)             # no success is not certainty
    assert lo == 0.0 and abs(hi - 0.2775) < 1e-3
    lo, hi = ablate.interval95([0.4, 0.5, 0.6], episodes=10)   # over seeds: t(2) = 4.30
    assert abs(lo - 0.2517) < 1e-3 and abs(hi - 0.7483) < 1e-3
    for per_seed in ([0.5], [0.4, 0.5], [0.4, 0.5, 0.6]):      # plain floats: they go to JSON
        assert all(type(x) is float for x in ablate.interval95(per_seed, episodes=10))


def test_ablate_results_name_only_the_seeds_finished(tmp_path, monkeypatch):
    """An ablation stopped after seed 0's rows: its files say seed 0, not the seeds asked for."""
    done = {"episodes_per_seed": 1, "suites": {s: {"success": 0.5, "per_task": {f"{s}/0": 0.5},
                                                   "failures": {"still held": 1}}
                                               for s in sim_tasks.SUITES}}

    def trained_and_evaluated(cfg, *args, **kw):
        if cfg.seed == 1:
            raise KeyboardInterrupt                        # Ctrl-C during seed 1's training
        return done
    monkeypatch.setattr(ablate, "trained_and_evaluated", trained_and_evaluated)
    with pytest.raises(KeyboardInterrupt):
        ablate.ablate(acvla.TrainConfig(), rows=("raw", "raw+sub"), seeds=(0, 1), view_rows=(),
                     probe_episodes=0, root=tmp_path / "runs", results=tmp_path, log=print)
    summary = json.loads((tmp_path / "ablation.json").read_text())
    assert summary["seeds"] == [0] and summary["row_seeds"] == {"raw": [0], "raw+sub": [0]}
    md = (tmp_path / "ablation.md").read_text()
    assert "| raw | x |  |  | 0 |" in md
    assert "| raw | 50 | 50 | 50 | 50 | still held 4 |" in md     # per pair, val and test suites


def test_ablate_does_not_train_a_model_its_results_folder_holds(tmp_path, monkeypatch):
    """A model finished on another machine (no run folder here) is read from RESULTS/models,
    and so is one of a seed not asked for; one evaluated on other episodes is left out."""
    base = acvla.TrainConfig()
    suites = {s: {"success": 0.5, "per_task": {f"{s}/0": 0.5}, "failures": {}}
              for s in sim_tasks.SUITES}
    (tmp_path / "models").mkdir()
    for seed, episodes in ((0, 10), (3, 10), (4, 20)):
        cfg = replace(base, **ablate.ABLATION_ROWS["raw"], seed=seed, out="elsewhere")
        (tmp_path / "models" / f"raw_seed{seed}.json").write_text(json.dumps(
            {"format": acvla.CKPT_FORMAT, "train_config": asdict(cfg), "exec_steps": cfg.exec_steps,
             "episodes_per_seed": episodes, "views": "both", "suites": suites}))
    trained = []

    def trained_and_evaluated(cfg, *args, **kw):
        trained.append(Path(cfg.out).parent.name)
        return {"episodes_per_seed": 10, "suites": suites}
    monkeypatch.setattr(ablate, "trained_and_evaluated", trained_and_evaluated)
    ablate.ablate(base, rows=("raw+sub", "raw"), seeds=(0,), view_rows=(), probe_episodes=0,
                  root=tmp_path / "runs", results=tmp_path, log=print)
    assert trained == ["raw+sub"]
    summary = json.loads((tmp_path / "ablation.json").read_text())
    assert summary["row_seeds"] == {"raw": [0, 3], "raw+sub": [0]}     # rows in the paper's order
    assert summary["seeds"] == [0, 3] and list(summary["rows"]) == ["raw", "raw+sub"]


def test_ablation_claims_read_the_numbers():
    def row(ind, ood, ci):
        return {"in_d": {"mean": ind, "ci95": (ind - .05, ind + .05)}, "ood": {"mean": ood, "ci95": ci}}
    rows = {"raw": row(0.9, 0.3, (0.2, 0.4)), "sub": row(0.5, 0.5, (0.4, 0.6)),
            "raw+sub": row(0.9, 0.45, (0.35, 0.55)), "raw+mask": row(0.88, 0.25, (0.15, 0.35)),
            "raw+sub+mask": row(0.89, 0.6, (0.5, 0.7))}
    claims = {c: ok for c, ok, _ in ablate.ablation_claims(rows)}
    assert claims["raw+sub+mask beats raw on OOD by >= 20 points"]
    assert claims["raw+sub+mask loses at most 3 In-D points to raw"]
    assert claims["their OOD 95% intervals are apart"]
    assert not claims["OOD: raw < raw+mask"]                   # 0.25 < 0.3: reported as failing
    assert claims["OOD: raw < raw+sub"] and claims["OOD: raw+sub < raw+sub+mask"]
    assert claims["sub-only collapses In-D (>= 10 points below raw)"]
    rows["raw+sub+mask"]["ood"]["ci95"] = (0.35, 0.7)          # overlapping intervals
    assert not {c: ok for c, ok, _ in ablate.ablation_claims(rows)}["their OOD 95% intervals are apart"]


def test_ablate_tiny_rows_are_reused_and_probe_sees_the_mask(_train_demos, tmp_path, monkeypatch,
                                                             capfd):
    monkeypatch.setattr(sim_tasks.Task, "max_steps", property(lambda task: 6))  # short episodes
    base = _train_cfg(_train_demos, tmp_path / "unused")
    logs = []
    kw = dict(rows=("raw", "raw+sub+mask"), seeds=(0,), episodes=1, view_rows=("raw",),
              probe_episodes=1, root=tmp_path / "runs", results=tmp_path / "results")
    summary = ablate.ablate(base, log=logs.append, **kw)
    assert set(summary["rows"]) == {"raw", "raw+sub+mask"}
    assert set(summary["views"]["raw"]) == {"both", "no_third", "no_wrist"}
    assert set(summary["probe"]) == {"raw", "raw+sub+mask"}
    assert set(summary["probe"]["raw"]) == {*probe.PROBE_GROUPS, "chunks"}
    md = (tmp_path / "results" / "ablation_tiny.md").read_text()
    assert "| raw+sub+mask | x | x | 1 | 0 |" in md and "Table 3" in md
    assert "| Spatial-Val | Goal-Val | Val |" in md     # the validation split, suite by suite
    # every picture is a valid SVG: the Table 2 bars beside the JSON, then `pictures`
    bars = ET.parse(tmp_path / "results" / "ablation_tiny.svg").getroot()
    assert bars.tag.endswith("svg") and len(bars.findall(".//{*}rect")) >= 1 + 4 + 2 * 4
    assert pictures.main(["--out", str(tmp_path / "assets"), "--demos", str(_train_demos),
                       "--image-size", "32", "--ablation", str(tmp_path / "results" / "ablation_tiny.json"),
                       "--ckpt", str(tmp_path / "runs" / "raw" / "seed0" / "checkpoint.pt"),
                       "--tries", "1"]) == 0
    frames = {n: len(ET.parse(tmp_path / "assets" / f"{n}.svg").getroot().findall(".//{*}image"))
              for n in ("scenes", "ablation", "filmstrip")}
    assert frames == {"scenes": 2 * len(sim_tasks.SUITES), "ablation": 0,
                      "filmstrip": 2 * 2 * 8}
    ck = acvla.load_checkpoint(tmp_path / "runs" / "raw+sub+mask" / "seed0" / "checkpoint.pt")
    assert ck["train_config"]["sub_ratio"] == 0.5 and ck["train_config"]["mask_prob"] == 1.0
    logs.clear()                           # second call, rows in 2 processes: nothing is redone
    capfd.readouterr()
    again = ablate.ablate(base, log=logs.append, jobs=2, **{**kw, "probe_episodes": 0})
    workers = capfd.readouterr().out
    assert "training" not in workers and any("2 in" in str(line) and "already" in str(line)
                                              for line in logs)    # read from RESULTS/models
    assert not any(str(l).startswith("training") for l in logs)
    assert json.loads(json.dumps(again["rows"])) == json.loads(json.dumps(summary["rows"]))
    logs.clear()                         # another re-planning interval: re-evaluated, not retrained
    ablate.ablate(replace(base, exec_steps=1), log=logs.append, **{**kw, "rows": ("raw",),
                                                                  "view_rows": (), "probe_episodes": 0})
    assert not any(str(l).startswith("training") for l in logs)
    assert any(str(l).startswith("evaluating") for l in logs)
    stored = json.loads((tmp_path / "runs" / "raw" / "seed0" / "eval.json").read_text())
    assert stored["exec_steps"] == 1
    # the probe logs chunks planned with closed fingers only, each group's weight per token
    ck = acvla.load_checkpoint(tmp_path / "runs" / "raw" / "seed0" / "checkpoint.pt")
    p = probe.AttentionProbe(ck)
    obs = sim_tasks.TaskEnv("goal/0", p.image_size).reset(0)
    p.predict_chunks([obs], ["put the red cube in the bowl"], _noise(p.cfg, 1, 0))
    assert p.log == []                                       # fingers open: not the place phase
    obs["gripper"] = np.float32(0.04)                        # fingers closed: the place phase
    p.predict_chunks([obs], ["put the red cube in the bowl"], _noise(p.cfg, 1, 0))
    assert len(p.log) == 1 and set(p.log[0]) == {*probe.PROBE_GROUPS, "actions"}
    assert all(0 < w < 1 for w in p.log[0].values())


def test_trained_place_instruction_same_scene_same_receptacle():
    train = sim_tasks.all_tasks(sim_tasks.TRAIN_SUITES)
    for task in sim_tasks.all_tasks(sim_tasks.OOD_SUITES):
        trained = next(t for t in train if t.instruction == swap.trained_place_instruction(task))
        assert trained.scene == task.scene and trained.steps[0][1] == task.steps[0][1]
    assert swap.trained_place_instruction(sim_tasks.TASKS["goal_ood"][0]) == \
        "put the yellow cube in the basket"
    with pytest.raises(ValueError, match="one pick-and-place"):
        swap.trained_place_instruction(sim_tasks.TASKS["long"][0])


def test_ablate_bad_flags_get_one_line(capsys):
    for argv, says in ((["--jobs", "0"], "--jobs 0"), (["--rows", "raw,nonsense"], "nonsense"),
                       (["--view-rows", "bogus"], "--view-rows bogus")):
        assert ablate.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and says in err, err


def test_ablate_rows_are_the_paper_then_our_additions():
    rows, cfg = ablate.ABLATION_ROWS, acvla.TrainConfig()
    for row in ("raw", "sub", "raw+sub", "raw+mask", "raw+sub+mask", "raw+sub+mask_p0.25"):
        o = replace(cfg, **rows[row])                       # the paper's recipe, no addition
        assert (o.recombine, o.rephrase, o.subgoal) == (0, 0, 0), row
    assert replace(cfg, **rows["raw+sub+mask"]).mask_prob == 1.0      # every place sample
    assert rows["default"] == {} and rows["default_train_pairs"] == {"recombine_pairs": "train"}
    add = [replace(cfg, **rows[r]) for r in ("+recombine", "+rephrase", "default")]
    assert [(o.recombine > 0, o.rephrase > 0, o.subgoal > 0) for o in add] == \
        [(True, False, False), (True, True, False), (True, True, True)]


def test_paired_difference_is_per_seed():
    def row(per_seed):
        return {k: {"per_seed": per_seed} for k in ("in_d", "val", "ood")}
    d = ablate.paired_difference(row([0.5, 0.6, 0.7]), row([0.6, 0.8]), [0, 1, 2], [1, 2])
    assert d["seeds"] == [1, 2] and np.allclose(d["ood"]["per_seed"], [0.0, 0.1])
    lo, hi = d["ood"]["ci95"]                         # t(1) = 12.71 over the two differences
    assert abs((hi - lo) / 2 - 12.71 * np.std([0.0, 0.1], ddof=1) / 2 ** 0.5) < 1e-9
    one = ablate.paired_difference(row([0.5]), row([0.7]), [3], [3])
    assert one["ood"]["ci95"] is None and abs(one["ood"]["mean"] - 0.2) < 1e-9


def test_views_blank_one_camera_at_inference(_train_demos, tmp_path, monkeypatch):
    monkeypatch.setattr(sim_tasks.Task, "max_steps", property(lambda task: 6))  # short episodes
    ckpt = acvla.train(_train_cfg(_train_demos, tmp_path / "run"), log=lambda *a, **k: None)
    p = views.BlankedCamera(acvla.load_checkpoint(ckpt), "no_wrist")
    seen = []
    monkeypatch.setattr(acvla.Policy, "predict_chunks",
                        lambda self, obs, *a: seen.append(obs) or np.zeros((len(obs), 8, 7)))
    obs = sim_tasks.TaskEnv("goal/0", p.image_size).reset(0)
    p.predict_chunks([obs], ["put the red cube in the bowl"], None)
    assert not seen[0][0]["wrist"].any() and np.array_equal(seen[0][0]["third"], obs["third"])
    monkeypatch.undo()
    monkeypatch.setattr(sim_tasks.Task, "max_steps", property(lambda task: 6))
    assert views.main(["--ckpt", str(ckpt), "--suites", "goal_ood", "--episodes", "1"]) == 0
    res = json.loads((tmp_path / "run" / "eval_no_wrist.json").read_text())
    assert res["views"] == "no_wrist" and res["trained"]["step"] == 6


def test_align_score_against_the_simulator_labels(capsys):
    demos = _data_expert_demos(2)
    subs = acvla.decompose_demos(demos, acvla.RuleDecomposer())
    als, _ = acvla.align_demos(demos, subs, acvla.AlignConfig())
    r = align_score.score_alignments(als, [np.asarray(d["subtask"]) for d in demos])
    assert r["true_boundaries"] == sum(len(s) - 1 for s in subs) and r["mismatched"] == 0
    assert r["within_2"] == len(r["errors"]) == r["true_boundaries"]
    als[0].reason = "left out"                        # a left-out demo misses its boundaries
    r = align_score.score_alignments(als, [np.asarray(d["subtask"]) for d in demos])
    assert r["within_2"] == r["true_boundaries"] - (len(subs[0]) - 1)


def test_paired_and_table2_read_the_results_files(tmp_path, capsys):
    root = Path(__file__).resolve().parents[1] / "results"
    assert paired.main(["rephrase0", "rephrase02", "--folder", str(root / "v3")]) == 0
    out = capsys.readouterr().out
    assert "Val   rephrase02 - rephrase0, seeds [0, 1, 2, 3]:" in out
    assert paired.main(["nonsense", "--folder", str(root / "v3")]) == 2
    for f in {p.format(s) for ps in table2.TABLES["v3s"].values() for p in ps for s in (0, 1)}:
        (tmp_path / f).parent.mkdir(exist_ok=True)
        (tmp_path / f).write_bytes((root / f).read_bytes())
    assert table2.main(["v3s", "--results", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "v3s" / "ablation.json").read_text())
    stored = json.loads((root / "v3s" / "ablation.json").read_text())
    for row, s in stored["rows"].items():             # the same figures as the table on main
        assert summary["rows"][row]["ood"]["mean"] == pytest.approx(s["ood"]["mean"])
