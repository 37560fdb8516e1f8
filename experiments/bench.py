"""Speed: ms per action chunk, training samples/s, and where a step or an evaluation goes.

    python -m experiments.bench                       # the default model, all threads
    python -m experiments.bench --tiny --profile      # and each part of a training step
    python -m experiments.bench --ckpt runs/default/checkpoint.pt   # where an evaluation goes

Run it alone: other jobs on the same cores inflate every figure (results/README.md, speed).
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

import acvla
import sim_tasks
from acvla import PolicyConfig, TrainConfig, VLAPolicy


def random_model_batch(cfg: PolicyConfig, B: int, g: torch.Generator, L: int = 12) -> dict:
    """Random inputs that follow the model's input contract (benchmarks and tests)."""
    S = cfg.image_size
    return dict(third=torch.randint(0, 256, (B, S, S, 3), generator=g, dtype=torch.uint8),
                wrist=torch.randint(0, 256, (B, S, S, 3), generator=g, dtype=torch.uint8),
                state=torch.randn(B, cfg.state_dim, generator=g),
                tokens=torch.randint(2, cfg.vocab_size, (B, L), generator=g),
                actions=torch.randn(B, cfg.horizon, cfg.action_dim, generator=g),
                mask_wrist=torch.rand(B, generator=g) < 0.3)


def bench_model(cfg: PolicyConfig, batch: int = 32, iters: int = 20) -> dict:
    """Medians on random inputs: ms per action chunk (sample_actions, batch 1, K Euler steps) and
    training samples/s (train()'s step: loss, backward, clip, optimiser, EMA)."""
    g = torch.Generator().manual_seed(0)
    model = VLAPolicy(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=True)
    ema = [p.detach().clone() for p in model.parameters()]
    one, data = random_model_batch(cfg, 1, g), random_model_batch(cfg, batch, g)
    lat, step = [], []
    for _ in range(5 + 5 * iters):  # the first 5 warm up allocator and kernels
        t0 = time.perf_counter()
        model.sample_actions(one["third"], one["wrist"], one["state"], one["tokens"],
                             torch.randn(1, cfg.horizon, cfg.action_dim, generator=g))
        lat.append(time.perf_counter() - t0)
    for _ in range(3 + iters):
        t0 = time.perf_counter()
        acvla.optimise(model, opt, list(model.parameters()), ema, data, g, 1.0, 0.999)
        step.append(time.perf_counter() - t0)
    return dict(params=sum(p.numel() for p in model.parameters()),
                ms_per_chunk=1e3 * float(np.median(lat[5:])),
                train_samples_per_s=batch / float(np.median(step[3:])))


def profile_train_step(cfg: PolicyConfig, ds: acvla.DemoDataset, batch: int = 32,
                       iters: int = 10) -> dict[str, float]:
    """Where a step of train() goes on a real dataset, ms per step (means after 3 warm-up
    steps): collate and model_inputs, each part of the forward pass (module hooks), backward,
    gradient clipping, optimiser, EMA."""
    rng = np.random.default_rng(0)
    tokens = acvla.Tokenizer.build(ds.instructions).encode(ds.instructions)  # (n_instr, L)
    model, g = VLAPolicy(cfg), torch.Generator().manual_seed(0)
    params = list(model.parameters())
    opt = torch.optim.AdamW(params, lr=1e-4, fused=True)
    ema = [p.detach().clone() for p in params]
    total: dict[str, float] = {}

    def add(name, seconds):
        total[name] = total.get(name, 0.0) + seconds

    def timed(name, fn):
        t0 = time.perf_counter()
        out = fn()
        add(name, time.perf_counter() - t0)
        return out

    parts = {"third CNN": [model.cam_third], "wrist CNN": [model.cam_wrist],
             "text + FiLM reader": [model.text, model.film_reader],
             "trunk": list(model.trunk), "DiT head": list(model.head)}
    for name, modules in parts.items():
        for m in modules:            # a module's forward time, from its pre-hook to its hook
            m.register_forward_pre_hook(lambda mod, _: setattr(mod, "t0", time.perf_counter()))
            m.register_forward_hook(lambda mod, *_, n=name: add(n, time.perf_counter() - mod.t0))
    for i in range(3 + iters):
        if i == 3:
            total.clear()            # the first 3 steps warm up
        b = timed("collate", lambda: acvla.collate(ds, rng.integers(0, len(ds.samples), batch)))
        x = timed("model_inputs", lambda: acvla.model_inputs(
            b["third"], b["wrist"], b["state"], tokens[b["instr"]], ds.stats, "cpu", 0.2, g))
        x.update(actions=b["actions"], mask_wrist=b["mask_wrist"])
        loss = timed("forward (all)", lambda: model(x, g))
        opt.zero_grad(set_to_none=True)
        timed("backward", loss.backward)
        timed("clip", lambda: torch.nn.utils.clip_grad_norm_(params, 1.0, foreach=True))
        timed("optimiser", opt.step)
        with torch.no_grad():
            timed("EMA", lambda: acvla.update_ema(ema, params, 0.999))
    return {k: 1e3 * v / iters for k, v in total.items()}


def profile_evaluation(policy: acvla.Policy, suites, episodes: int) -> dict[str, float]:
    """Where an evaluation goes, wall-clock seconds: the policy (act_batch) and the rest, the
    envs stepping in their threads plus the harness (sim_tasks.py bench splits an env step)."""
    spent, act_batch = [0.0], policy.act_batch

    def timed_act_batch(*args):
        t0 = time.perf_counter()
        out = act_batch(*args)
        spent[0] += time.perf_counter() - t0
        return out

    policy.act_batch = timed_act_batch
    t0 = time.perf_counter()
    res = sim_tasks.evaluate(policy, suites, episodes, log=lambda *_: None)
    total = time.perf_counter() - t0
    return {"policy": spent[0], "envs and harness": total - spent[0], "total": total,
            "episodes": sum(len(sim_tasks.TASKS[s]) * episodes for s in suites),
            "success": res["avg"]}


def cmd_bench(args) -> int:
    torch.set_num_threads(args.threads or torch.get_num_threads())
    train_cfg = acvla.config_from_args(TrainConfig, args, **(acvla.TINY if args.tiny else {}))
    vocab = len(acvla.Tokenizer.build([t.instruction for t in sim_tasks.all_tasks()]))
    cfg = train_cfg.policy_config(vocab, 24)
    print(f"{'tiny' if args.tiny else 'default'} model, {torch.get_num_threads()} threads, "
          f"{args.repeats} run(s):")
    for _ in range(args.repeats):
        r = bench_model(cfg, batch=args.batch_size)
        print(f"  train() step: {r['train_samples_per_s']:6.0f} samples/s at batch "
              f"{args.batch_size};  inference {r['ms_per_chunk']:5.1f} ms per chunk "
              f"(H={cfg.horizon}, K={cfg.num_euler_steps}, batch 1)")
    if args.profile:
        ds = acvla.prepare_dataset(train_cfg, acvla.RuleDecomposer())
        print(f"where a training step goes (batch {args.batch_size}, ms, means):")
        for name, ms in profile_train_step(cfg, ds, args.batch_size).items():
            print(f"  {name:20s} {ms:7.2f}")
    if args.ckpt:
        suites = sim_tasks.parse_suites(args.suites)
        p = profile_evaluation(acvla.load_policy(args.ckpt), suites, args.episodes)
        print(f"where an evaluation goes ({p['episodes']} episodes of {', '.join(suites)}, "
              f"{p['total']:.1f} s, success {100 * p['success']:.1f}%):")
        for name in ("policy", "envs and harness"):
            print(f"  {name:16s} {p[name]:6.1f} s  {100 * p[name] / p['total']:4.0f}%")
    return 0


def build_parser() -> argparse.ArgumentParser:
    q = argparse.ArgumentParser(prog="python -m experiments.bench",
                                description=__doc__.split("\n\n")[0])
    q.add_argument("--tiny", action="store_true", help="the tiny model (and tiny demos)")
    q.add_argument("--batch-size", type=int, default=32, help="training batch")
    q.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    q.add_argument("--repeats", type=int, default=1, help="runs of the model benchmark")
    q.add_argument("--profile", action="store_true", help="also time each part of a step, on "
                   "the demos of --demos (made if missing)")
    q.add_argument("--demos", default=None, help="demo folder of the profile (default: train's)")
    q.add_argument("--ckpt", default=None, help="also profile an evaluation of this checkpoint")
    q.add_argument("--suites", default="goal,goal_ood", help="suites of that evaluation")
    q.add_argument("--episodes", type=int, default=5, help="episodes per task of that evaluation")
    return q


def main(argv: list[str] | None = None) -> int:
    return acvla.run(cmd_bench, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
