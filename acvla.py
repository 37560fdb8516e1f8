"""acvla.py -- AC-VLA (Action Compositional learning for VLA policies), in one readable file.

The training recipe of the AC-VLA paper, top to bottom, written to be read and copied from:

  sec. 3.2.1  decomposition: an instruction becomes ordered sub-task instructions (rules offline,
              or any OpenAI-compatible LLM), and a proprioceptive aligner cuts each demo at
              gripper transitions and low-displacement chunks (eq. 2);
  sec. 3.2.2  mixed training: every mini-batch holds a fixed share r of sub-task samples; the
              policy is pi0.5-style, a DiT action head trained by flow matching (eq. 3-4);
  sec. 3.3    state-conditioned asymmetric masking: the wrist view is hidden from attention
              while the gripper holds an object, at training time only;
  beyond      recombined and rephrased instructions and a training-only loss on where the hand
              goes next, our additions, in one section of their own.
The benchmark and its evaluation harness are in sim_tasks.py; the paper's experiments (Tables 2-3,
Figure 5) in experiments/.

Commands (CPU):
    python acvla.py train --tiny                         # the whole recipe in about a minute
    python acvla.py train                                # the default policy
    python acvla.py decompose "pick up the red cube and place it on the plate"
    python acvla.py align --demos data/demos             # eps, cuts, a timeline
    python acvla.py eval --ckpt runs/default/checkpoint.pt --episodes 20
    python -m pytest -q test_acvla.py experiments/test_experiments.py

Shape legend:
    B  batch            T  steps of one demo       M  steps of all demos, concatenated
    H  action chunk     D  action width (7)        Q  state width (7)
    S  image side       L  words per instruction   C  width of the prefix, Ch of the action head

Conventions (the demo format of sim_tasks.save_demo):
    20 Hz control; observation t is taken before action t. ee_pose = xyz (m, world frame) + rpy
    (rad); state q_t = ee_pose + finger opening (m). actions[t] = delta xyz (m/step), delta rpy
    (rad/step), gripper command (-1 open, +1 close). A `closed` array is bool, True = closed.
    The "place" phase of a step: inside a place sub-task with the gripper closed, carrying the
    object to its target; those are the steps whose wrist view the mask hides (sec. 3.3).
    Flow time: tau = 0 is noise, tau = 1 is data (the paper's; openpi's code runs the other way).
"""
from __future__ import annotations

import argparse
import collections
import http.client
import inspect
import json
import math
import os
import platform
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import warnings
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import sim_tasks


# ==============================================================================================
# Configs (and the two helpers every section uses)
# ==============================================================================================
def check(ok: bool, what: str, hint: str) -> None:
    """Raise ValueError('what: hint') unless ok: the one-line error of bad input."""
    if not ok:
        raise ValueError(f"{what}: {hint}")


def write_atomic(path: str | Path, data) -> None:
    """Write text (or call data(tmp_path)), then rename over path: a crash leaves the old file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if callable(data):
        data(tmp)
    else:
        tmp.write_text(data)
    os.replace(tmp, path)


def provenance() -> dict:
    """What made a file, stored in every checkpoint and results file: the command line, the git
    commit of this file's folder ('+dirty' with uncommitted changes), the CPU, torch's threads,
    the date."""
    def git(*args):
        try:
            return subprocess.run(["git", "-C", str(Path(__file__).resolve().parent), *args],
                                  capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    commit = git("rev-parse", "HEAD") or "unknown (not a git checkout)"
    dirty = git("status", "--porcelain", "--untracked-files=no")
    cpu = platform.processor() or platform.machine()
    if Path("/proc/cpuinfo").is_file():
        cpu = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                    if line.startswith("model name")), cpu)
    return {"command": shlex.join([Path(sys.executable).name, *sys.argv]),
            "commit": commit + ("+dirty" if dirty else ""), "cpu": cpu,
            "threads": torch.get_num_threads(), "torch": str(torch.__version__),
            "date": time.strftime("%Y-%m-%d %H:%M:%S %z")}


@dataclass
class AlignConfig:
    """The proprioceptive aligner (sec. 3.2.1, eq. 2)."""

    disp_horizon: int = 6
    """H of eq. 2 in steps: chunks must fit inside the expert's 6-8 step pauses (README)"""
    eps: float | None = None
    """displacement threshold epsilon in m/step; default: fit by two-means on log D"""
    gripper: str = "command"
    """g of eq. 2: 'command' (closed iff actions[:, 6] > 0) or 'opening' (finger opening)"""
    opening_threshold: float = 0.06
    """m; an opening below this reads as closed (fully open is 0.07, objects are narrower)"""
    min_run: int = 3
    """gripper runs shorter than this many steps are flicker and are debounced away"""

    def __post_init__(self):
        check(self.disp_horizon >= 2, f"--disp-horizon {self.disp_horizon}", "use 4-8 steps")
        check(self.eps is None or 0 < self.eps < math.inf, f"--eps {self.eps}", "must be > 0")
        check(self.gripper in ("command", "opening"), f"--gripper {self.gripper}",
              "use command or opening")
        check(self.opening_threshold > 0 and self.min_run >= 1, f"--opening-threshold "
              f"{self.opening_threshold} --min-run {self.min_run}", "must be > 0 and >= 1")


@dataclass
class LLMConfig:
    """An OpenAI-compatible chat-completions endpoint (vLLM, llama.cpp server, Ollama, ...)."""

    url: str
    """base URL such as http://127.0.0.1:8000/v1; requests go to {url}/chat/completions"""
    model: str
    """model name as the server knows it, e.g. Qwen2.5-7B-Instruct"""
    api_key: str = ""
    """bearer token; empty for local servers"""
    timeout_s: float = 30.0
    """seconds per request"""

    def __post_init__(self):
        check(re.match(r"^https?://", self.url) is not None, f"--llm-url {self.url!r}",
              "give an http(s) base URL such as http://127.0.0.1:8000/v1")
        check(bool(self.model), "--llm-model", "name the served model")
        check(self.timeout_s > 0, f"--llm-timeout {self.timeout_s}", "must be > 0 seconds")


@dataclass
class PolicyConfig:
    """The model's sizes; built by TrainConfig.policy_config, stored in the checkpoint."""

    vocab_size: int = 64                     # len(Tokenizer) of the training texts
    max_text_len: int = 24                   # most words an instruction may have
    image_size: int = 64                     # S, square camera images (32..96)
    horizon: int = 8                         # H, actions per chunk
    action_dim: int = 7                      # D: delta xyz, delta rpy, gripper command
    state_dim: int = 7                       # Q: ee xyz, rpy, finger opening
    proprio: str = "height"                  # what of the state the model sees (policy_state)
    cnn_channels: tuple[int, ...] = (16, 32, 64, 128)   # per conv block of a camera encoder
    cnn_strides: tuple[int, ...] = (2, 2, 2, 1)         # 64 px -> an 8x8 final map
    keypoints: int = 32                      # spatial-softmax keypoints, one image token
    pool_grid: int = 2                       # final map pooled to G x G more image tokens
    width: int = 128                         # C, text encoder and prefix trunk
    heads: int = 4                           # attention heads of text encoder and trunk
    text_depth: int = 1                      # layers over the words alone (they feed FiLM)
    trunk_depth: int = 2                     # layers over [third | wrist | text], the "VLM"
    head_width: int = 128                    # Ch, the DiT action head
    head_depth: int = 2                      # DiT layers; only these run K times per chunk
    head_heads: int = 4                      # attention heads of the DiT head
    mlp_ratio: int = 4                       # MLP hidden size / width
    num_euler_steps: int = 10                # K of eq. 4
    tau_beta_alpha: float = 1.5              # p(tau) = Beta((s - tau)/s; alpha, 1), pi0's
    tau_max: float = 0.999                   # s, the largest tau drawn in training

    def __post_init__(self):
        self.cnn_channels = tuple(self.cnn_channels)   # lists come back from the checkpoint
        self.cnn_strides = tuple(self.cnn_strides)
        check(32 <= self.image_size <= 96, f"--image-size {self.image_size}",
              "use 32..96 px (or change cnn_strides)")
        check(self.proprio in ("gripper", "height", "full"), f"--proprio {self.proprio}",
              "gripper, height or full")

    @property
    def image_tokens(self) -> int:
        """Ni, tokens per camera: one keypoint token + pool_grid^2 pooled tokens."""
        return 1 + self.pool_grid ** 2

    @classmethod
    def tiny(cls, **overrides) -> "PolicyConfig":
        """The one size dial's small model: same horizon and inputs, a fraction of the compute."""
        small = dict(cnn_channels=(16, 32, 32), cnn_strides=(2, 2, 2), keypoints=16, width=64,
                     heads=2, trunk_depth=1, head_width=64, head_heads=2, head_depth=1,
                     mlp_ratio=2)
        return cls(**{**small, **overrides})


@dataclass
class TrainConfig:
    """One training run. `--tiny` starts from TINY instead (the one size dial)."""

    demos: str = "data/demos"
    """demo folder; generated with the simulator's expert when it has no index.json"""
    demos_per_task: int = 30
    """expert demos per training task, when the folder is generated"""
    image_size: int = 64
    """camera images are S x S pixels"""
    steps: int = 12000
    """optimiser steps"""
    batch_size: int = 32
    """B, samples per mini-batch (over all processes under torchrun)"""
    lr: float = 3e-4
    """peak AdamW learning rate"""
    warmup: int = 300
    """linear warm-up steps before the cosine decay to lr / 10"""
    weight_decay: float = 0.01
    """AdamW weight decay"""
    grad_clip: float = 1.0
    """max global gradient norm"""
    ema: float = 0.999
    """EMA decay of the weights that are evaluated and deployed; 0 = no EMA"""
    sub_ratio: float = 0.5
    """r, share of sub-task samples in every batch (0 = raw demos only, 1 = sub-tasks only)"""
    mask_prob: float = 0.25
    """chance that a place-phase sample's wrist view is hidden (sec. 3.3; 0 = off, --no-mask)"""
    recombine: float = 0.5
    """chance that a full-demo sample's instruction is recombined (README; 0 = off)"""
    recombine_pairs: str = "suite"
    """'suite': any phrase of the suite; 'train': only (object, target) pairs a demo shows"""
    rephrase: float = 0.2
    """chance that a full-demo sample is told in other words, REPHRASINGS (README; 0 = off)"""
    proprio: str = "height"
    """state the policy sees: 'height' (opening + ee z), 'gripper' (opening), 'full' (+ ee pose)"""
    state_noise: float = 0.2
    """std of Gaussian noise on the normalised state in training"""
    subgoal: float = 0.2
    """weight of the training-only loss on where the hand goes next (SubgoalLoss; 0 = off)"""
    horizon: int = 8
    """H, actions per predicted chunk"""
    exec_steps: int = 2
    """actions of each chunk executed before re-planning (rollouts only)"""
    seed: int = 0
    """seeds init, batches and noise (generated demos always use seed 0: one set for every seed)"""
    out: str = "runs/default"
    """run folder: checkpoint.pt, train_log.jsonl, eval.json"""
    device: str = "auto"
    """auto (cuda -> mps -> cpu), or a torch device such as cpu or cuda:1"""
    log_every: int = 100
    """steps between progress lines"""
    ckpt_every: int = 1000
    """steps between checkpoints (one is always written at the end)"""
    tiny: bool = False
    """the tiny model and data (PolicyConfig.tiny)"""
    align: AlignConfig = field(default_factory=AlignConfig)
    """the aligner's settings (its own flags)"""

    def __post_init__(self):
        for name in ("steps", "batch_size", "demos_per_task", "log_every", "ckpt_every"):
            flag = "--" + name.replace("_", "-")
            check(getattr(self, name) >= 1, f"{flag} {getattr(self, name)}", "must be >= 1")
        check(0 <= self.sub_ratio <= 1, f"--sub-ratio {self.sub_ratio}", "a share in [0, 1]")
        check(1 <= self.exec_steps <= self.horizon, f"--exec-steps {self.exec_steps}",
              f"between 1 and the horizon {self.horizon}")
        check(0 <= self.mask_prob <= 1, f"--mask-prob {self.mask_prob}", "a probability in [0, 1]")
        check(0 <= self.recombine <= 1, f"--recombine {self.recombine}", "a probability in [0, 1]")
        check(0 <= self.rephrase <= 1, f"--rephrase {self.rephrase}", "a probability in [0, 1]")
        check(self.subgoal >= 0, f"--subgoal {self.subgoal}", "a loss weight >= 0; 0 = off")
        check(self.recombine_pairs in ("suite", "train"), f"--recombine-pairs "
              f"{self.recombine_pairs}", "suite or train")
        check(self.state_noise >= 0 and self.lr > 0, f"--state-noise {self.state_noise} --lr "
              f"{self.lr}", "noise must be >= 0, the learning rate > 0")
        check(0 <= self.ema < 1, f"--ema {self.ema}", "a decay in [0, 1), e.g. 0.999; 0 = off")
        if isinstance(self.align, dict):               # as stored in a checkpoint
            self.align = AlignConfig(**self.align)
        self.policy_config(64, 24)                     # --image-size and --proprio checks

    def policy_config(self, vocab_size: int, max_text_len: int) -> PolicyConfig:
        make = PolicyConfig.tiny if self.tiny else PolicyConfig
        return make(vocab_size=vocab_size, max_text_len=max_text_len, image_size=self.image_size,
                    horizon=self.horizon, proprio=self.proprio)


TINY = dict(demos="data/demos_tiny", demos_per_task=4, image_size=32, steps=1200, lr=1e-3,
            warmup=50, ema=0.99, horizon=4, out="runs/tiny", log_every=100, ckpt_every=600,
            tiny=True)
# ==============================================================================================
# Decomposer (sec. 3.2.1): instruction -> ordered sub-task instructions
# ==============================================================================================
# The paper asks an LLM for {l_1, ..., l_N}, N chosen by the LLM. Here a decomposer is anything
# with .decompose(instruction) -> list[str]. Sub-task strings are lowercase and follow one
# grammar, the one the simulator's ground-truth sub-tasks use:
#     pick-and-place of X onto Y  ->  "pick up X", "place it <prep> Y"
# X keeps its spatial qualifier ("the black bowl next to the plate" says WHICH bowl), and the
# place names the target alone: the object is already in the hand, and naming it ties the place
# to the object (README, "Design choices"). Any other action (turn on, open, close, push) is
# one sub-task, pronouns resolved.
class DecomposeWarning(UserWarning):
    """A decomposer fell back (an unparsed instruction, an LLM failure)."""


class Decomposer(Protocol):
    def decompose(self, instruction: str) -> list[str]:
        """One instruction -> its ordered sub-task instructions (N >= 1, the decomposer's call)."""


def check_instruction(instruction) -> str:
    """The instruction with outer and repeated whitespace removed; ValueError if not text."""
    check(isinstance(instruction, str) and bool(instruction.strip()),
          f"instruction {instruction!r}", "give a non-empty string")
    return " ".join(instruction.split())


_PICK_VERBS = {"pick", "grab", "grasp", "take", "lift"}
_PLACE_VERBS = {"put", "place", "set", "stack", "drop", "insert"}
_OTHER_VERBS = {"turn", "open", "close", "shut", "push", "pull", "press", "flip", "slide",
                "wipe", "rotate", "switch", "twist", "move"}
_VERBS = _PICK_VERBS | _PLACE_VERBS | _OTHER_VERBS
_CONNECTORS = {"and", "then", ",", ";"}          # words that may join two clauses
_LEADING = {"please", "first", "now", "finally"}  # dropped at the start of a clause
_DETERMINERS = {"the", "a", "an"}
# after a pick/place verb these start its object, so the verb opens a clause even with no
# connector before it: "... on the plate pick up the cube ..." is two clauses
_CLAUSE_OPENERS = {"up", "down", "it", "both"} | _DETERMINERS
# where the target of a placement starts; longest alternatives first, matched at word bounds
_TARGET_PREP = re.compile(r"\b(on top of|to the (?:left|right|front|back) of|in front of|"
                          r"next to|onto|into|inside|on|in|under|behind|beside)\b")
# a word that starts an object's location qualifier ("the bowl NEXT to the plate")
_QUALIFIER_WORDS = {"between", "next", "near", "on", "in", "inside", "from", "at", "under",
                    "behind", "beside", "by", "to", "above", "below", "atop", "that", "which",
                    "closest", "nearest", "farthest"}


def strip_qualifier(noun_phrase: str) -> str:
    """'the black bowl between the plate and the ramekin' -> 'the black bowl'."""
    words = noun_phrase.split()
    first = 2 if words and words[0] in _DETERMINERS else 1  # keep determiner + one word at least
    for i in range(first, len(words)):
        if words[i] in _QUALIFIER_WORDS:
            return " ".join(words[:i])
    return noun_phrase


def _split_objects(text: str) -> list[str]:
    """'the red cube and the blue cylinder' -> two objects; 'the yellow and white mug' -> one;
    an 'and' after 'between' belongs to the qualifier ('between the plate and the ramekin')."""
    words, parts, cur = text.split(), [], []
    for w, nxt in zip(words, words[1:] + [""]):
        if w == "and" and nxt in _DETERMINERS and cur and "between" not in cur:
            parts.append(" ".join(cur))
            cur = []
        else:
            cur.append(w)
    return [p for p in parts + [" ".join(cur)] if p]


def _singular(noun_phrase: str) -> str:
    """'moka pots' -> 'moka pot', 'boxes' -> 'box' (the last word only)."""
    head, _, last = noun_phrase.rpartition(" ")
    last = last[:-2] if re.search(r"(x|s|ch|sh)es$", last) else \
        last[:-1] if last.endswith("s") and not last.endswith("ss") else last
    return f"{head} {last}".strip()


class _ParseError(Exception):
    """Why RuleDecomposer gave up on an instruction."""


class RuleDecomposer:
    """Offline decomposer for LIBERO-style phrasing; no model, deterministic.

    Clauses joined by 'and' / 'then' / commas (or run together), each starting with a verb:
        pick up X [and place it on Y]    put/place/stack X on/in/... Y    put both X and Y in Z
        put both Xs on Z                 turn on / open / close / push ... (one sub-task each)
    'it' is the last noun phrase of the previous clause ("turn on the stove and put the moka pot
    on it"); a bare 'inside' means inside it. What it cannot parse comes back whole, with a
    DecomposeWarning, never as a wrong sub-task.

    >>> RuleDecomposer().decompose("pick up the red cube and place it on the plate")
    ['pick up the red cube', 'place it on the plate']
    """

    name = "rules"

    def decompose(self, instruction: str) -> list[str]:
        text = check_instruction(instruction)
        try:
            return self._parse(text.lower().rstrip(".!"))
        except _ParseError as e:
            warnings.warn(DecomposeWarning(f"rule decomposer cannot parse {text!r} ({e}); "
                                           f"keeping it as one sub-task"), stacklevel=2)
            return [text]

    def _parse(self, text: str) -> list[str]:
        tokens = text.replace(",", " , ").replace(";", " ; ").split()
        clauses, cur = [], []
        for tok, nxt in zip(tokens, tokens[1:] + [""]):  # a verb after a connector opens one
            run_on = tok in _PICK_VERBS | _PLACE_VERBS and nxt in _CLAUSE_OPENERS
            if tok in _VERBS and cur and (cur[-1] in _CONNECTORS or run_on):
                while cur and cur[-1] in _CONNECTORS:
                    cur.pop()
                clauses.append(cur)
                cur = []
            cur.append(tok)
        subtasks: list[str] = []
        noun_phrases: list[str] = []  # every noun phrase mentioned so far, in order
        for words in clauses + [cur]:
            while words and words[0] in _LEADING:
                words = words[1:]
            if not words:
                raise _ParseError("empty clause")
            new, nps = self._clause(words, noun_phrases[-1] if noun_phrases else None, subtasks)
            subtasks += new
            noun_phrases += nps
        return subtasks

    @staticmethod
    def _resolve(np_text: str, referent: str | None) -> str:
        if re.search(r"\b(them|they|these|those)\b", np_text):
            raise _ParseError(f"cannot resolve the plural pronoun in {np_text!r}")
        if re.search(r"\bit\b", np_text):
            if referent is None:
                raise _ParseError("'it' with nothing before it to refer to")
            np_text = re.sub(r"\bit\b", referent, np_text)
        return np_text

    def _clause(self, words: list[str], referent: str | None,
                done: list[str]) -> tuple[list[str], list[str]]:
        """One clause -> (its sub-tasks, the noun phrases it mentions, last = 'it' next)."""
        verb, rest = words[0], words[1:]
        if verb in _PICK_VERBS:
            if rest[:1] == ["up"]:            # pick up X
                rest = rest[1:]
            elif rest[-1:] == ["up"]:         # pick X up
                rest = rest[:-1]
            obj = self._resolve(" ".join(rest), referent)
            if not obj:
                raise _ParseError(f"'{verb}' without an object")
            return [f"pick up {obj}"], [obj]
        if verb in _PLACE_VERBS:
            body = " ".join(rest[1:] if rest[:1] == ["down"] else rest)
            m = next((m for m in _TARGET_PREP.finditer(body) if m.start() > 0), None)
            if m is None:
                raise _ParseError(f"'{verb} {body}' names no target (on/in/... what?)")
            obj_text, prep, target = body[:m.start()].strip(), m.group(1), body[m.end():].strip()
            if not target:                    # "put the bowl inside": inside the last noun
                if referent is None:
                    raise _ParseError(f"'{prep}' with no target to refer to")
                target = referent
            target = self._resolve(target, referent)
            if re.search(r"\band\b", target) and "between" not in target:
                raise _ParseError(f"several targets in {target!r}")
            both = obj_text.startswith("both ")
            objects = _split_objects(obj_text[5:] if both else obj_text)
            if both and len(objects) == 1:    # "both moka pots": two objects of one kind
                noun = _singular(re.sub(r"^(the|these|those) ", "", objects[0]))
                objects = [f"the first {noun}", f"the second {noun}"]
            objects = [self._resolve(o, referent) for o in objects]
            if not objects:
                raise _ParseError(f"'{verb}' without an object")
            last = done[-1][len("pick up "):] if done and done[-1].startswith("pick up ") else None
            new = []
            for obj in objects:              # held = the previous clause just picked it up
                if new or last is None or strip_qualifier(last) != strip_qualifier(obj):
                    new.append(f"pick up {obj}")
                new.append(f"place it {prep} {target}")
            return new, objects + [target]
        if verb in _OTHER_VERBS:
            text = self._resolve(" ".join(words), referent)
            body = text.split(" ", 1)[1] if " " in text else ""
            if verb in ("turn", "switch") and body.split(" ", 1)[0] in ("on", "off"):
                body = body.split(" ", 1)[1] if " " in body else ""
            m = next((m for m in _TARGET_PREP.finditer(body) if m.start() > 0), None)
            nps = [body[:m.start()].strip(), body[m.end():].strip()] if m else [body]
            return [text], [n for n in nps if n]
        raise _ParseError(f"clause {' '.join(words)!r} does not start with a known verb")


# The LLM prompt: the grammar above as a system message, then few-shot pairs as user/assistant
# turns whose answers are exactly the rules' (a test checks it): both write the same strings.
LLM_SYSTEM_PROMPT = """\
You split a robot manipulation instruction into the ordered sub-tasks a robot arm carries out.
Reply with a JSON array of strings and nothing else: no prose, no code fence.
Rules:
- every pick-and-place becomes two sub-tasks: "pick up <object>" then "place it <on/in/...> \
<target>";
- keep a spatial qualifier with the object in the pick sub-task ("pick up the black bowl next to \
the plate"); the place sub-task names only the target ("place it on the plate");
- replace pronouns and bare "inside" by the noun they refer to;
- any other action (turn on, open, close, push) is one sub-task;
- between 1 and 8 sub-tasks, lowercase, in the order they are executed."""
LLM_FEW_SHOT = (
    ("pick up the red cube and place it on the plate",
     ["pick up the red cube", "place it on the plate"]),
    ("put both the red cube and the blue cylinder in the tray",
     ["pick up the red cube", "place it in the tray",
      "pick up the blue cylinder", "place it in the tray"]),
    ("pick up the black bowl between the plate and the ramekin and place it on the plate",
     ["pick up the black bowl between the plate and the ramekin", "place it on the plate"]),
    ("turn on the stove and put the moka pot on it",
     ["turn on the stove", "pick up the moka pot", "place it on the stove"]),
    ("put the black bowl in the bottom drawer of the cabinet and close it",
     ["pick up the black bowl", "place it in the bottom drawer of the cabinet",
      "close the bottom drawer of the cabinet"]),
)
MAX_SUBTASKS = 8
_STOPWORDS = {"the", "and", "then", "pick", "place", "put", "set", "both", "into", "onto", "top",
              "inside", "from", "with", "next", "left", "right", "front", "back", "its", "them"}


def _content_words(text: str) -> set[str]:
    return {w for w in re.findall(r"[a-z0-9]+", text.lower()) if len(w) >= 3
            and w not in _STOPWORDS}


def llm_messages(instruction: str) -> list[dict]:
    """The chat messages sent for one instruction: system prompt, few-shot turns, the question."""
    msgs = [{"role": "system", "content": LLM_SYSTEM_PROMPT}]
    for question, answer in LLM_FEW_SHOT:
        msgs += [{"role": "user", "content": question},
                 {"role": "assistant", "content": json.dumps(answer)}]
    return msgs + [{"role": "user", "content": instruction}]


def parse_llm_reply(content: str, instruction: str) -> list[str]:
    """An LLM reply -> its sub-tasks, or ValueError saying why it is refused: it must be a JSON
    array (optionally in one ```json fence) of 1..MAX_SUBTASKS strings, each sharing a content
    word with the instruction. They come back lowercase, like the rules' strings."""
    text = str(content).strip()
    fence = re.fullmatch(r"```(?:json)?\s*(.*?)\s*```", text, flags=re.S)
    try:
        subs = json.loads(fence.group(1) if fence else text)
    except json.JSONDecodeError as e:
        raise ValueError(f"reply is not JSON ({e.msg}): {text[:80]!r}") from None
    if not isinstance(subs, list):
        raise ValueError(f"reply is JSON {type(subs).__name__}, not an array of strings")
    if not 1 <= len(subs) <= MAX_SUBTASKS:
        raise ValueError(f"reply has {len(subs)} sub-tasks, expected 1 to {MAX_SUBTASKS}")
    if not all(isinstance(s, str) and s.strip() for s in subs):
        raise ValueError(f"reply holds empty or non-string items: {subs!r}")
    subs = [" ".join(s.lower().split()).rstrip(".") for s in subs]
    known = _content_words(instruction)
    for s in subs:
        if known and not (_content_words(s) & known):
            raise ValueError(f"sub-task {s!r} mentions nothing of the instruction")
    return subs


class LLMError(Exception):
    """The endpoint could not be reached or answered with an HTTP error."""


def chat_completion(cfg: LLMConfig, messages: list[dict]) -> str:
    """POST to {url}/chat/completions (urllib only) -> choices[0].message.content, or LLMError
    naming the cause. One attempt: the caller falls back to the rules (LLMDecomposer)."""
    url = cfg.url.rstrip("/").removesuffix("/chat/completions") + "/chat/completions"
    body = json.dumps({"model": cfg.model, "messages": messages, "temperature": 0.0,
                       "max_tokens": 256}).encode()
    headers = {"Content-Type": "application/json"}
    if cfg.api_key:
        headers["Authorization"] = f"Bearer {cfg.api_key}"
    try:
        req = urllib.request.Request(url, data=body, headers=headers, method="POST")
        with urllib.request.urlopen(req, timeout=cfg.timeout_s) as resp:
            reply = json.loads(resp.read().decode("utf-8", "replace"))
        return reply["choices"][0]["message"]["content"]
    except urllib.error.HTTPError as e:
        raise LLMError(f"HTTP {e.code} from {url}") from None
    except (KeyError, IndexError, TypeError, json.JSONDecodeError):
        raise LLMError(f"{url}: the reply has no choices[0].message.content") from None
    except (OSError, http.client.HTTPException) as e:  # refused, unreachable, timed out
        reason = getattr(e, "reason", e)
        raise LLMError(f"no reply from {url} within {cfg.timeout_s:g} s" if isinstance(
            reason, TimeoutError) else f"cannot reach {url} ({reason})") from None


class LLMDecomposer:
    """The paper's decomposer: an OpenAI-compatible LLM. On any failure it warns, keeps the cause
    in .fallbacks[instruction] and answers with the rules: a dataset build never stops on it."""

    def __init__(self, cfg: LLMConfig, fallback: Decomposer | None = None):
        self.cfg, self.fallback = cfg, fallback or RuleDecomposer()
        self.fallbacks: dict[str, str] = {}
        self.name = f"llm:{cfg.model}"

    def decompose(self, instruction: str) -> list[str]:
        text = check_instruction(instruction)
        try:
            subs = parse_llm_reply(chat_completion(self.cfg, llm_messages(text)), text)
            self.fallbacks.pop(text, None)
            return subs
        except (LLMError, ValueError) as e:
            self.fallbacks[text] = str(e)
            warnings.warn(DecomposeWarning(f"LLM decomposer failed on {text!r}: {e}; using the "
                                           f"rule-based decomposer"), stacklevel=2)
            return self.fallback.decompose(text)


class CachedDecomposer:
    """Decomposes each instruction once, the answers kept in a JSON file for reruns:
    {"decomposer": name, "entries": {instruction: [sub-task, ...]}}. A cache written by another
    decomposer is refused; an LLM's fallback answers are not kept (asked again next time)."""

    def __init__(self, inner: Decomposer, path: str | Path):
        self.inner, self.path = inner, Path(path)
        self.name = getattr(inner, "name", type(inner).__name__)
        try:
            data = json.loads(self.path.read_text()) if self.path.exists() else {}
        except json.JSONDecodeError as e:
            raise ValueError(f"{self.path}: not a decomposition cache ({e})") from None
        check(data.get("decomposer", self.name) == self.name, f"{self.path}", f"written by "
              f"decomposer {data.get('decomposer')!r}, not {self.name!r}; use another --cache")
        self.entries: dict[str, list[str]] = data.get("entries", {})

    def decompose(self, instruction: str) -> list[str]:
        key = check_instruction(instruction)
        if key not in self.entries:
            subs = self.inner.decompose(key)
            if key in getattr(self.inner, "fallbacks", {}):
                return subs
            self.entries[key] = subs
            write_atomic(self.path, json.dumps({"decomposer": self.name,
                                                "entries": self.entries}, indent=1))
        return list(self.entries[key])


# ==============================================================================================
# Aligner (sec. 3.2.1, eq. 2): cut each demo into the stretches of its sub-instructions
# ==============================================================================================
# For a demo with end-effector poses p (T, 6) and gripper states g (T,), eq. 2 reads
#     D(A_t)  = 1/H * sum_{i=1}^{H-1} || p_{t+i} - p_{t+i-1} ||_2       (chunk A_t = steps t..t+H-1)
#     seg(t)  = [ g_t != g_{t-1}  or  D(A_t) < eps ]
# Decisions this implementation makes where the paper is silent:
#   * p is the xyz part of ee_pose: rpy jumps by 2 pi where it wraps around, and a norm over
#     metres and radians together has no unit.
#   * chunks running past the end see the last pose repeated (zero motion), as the datasets do.
#   * g is binarised (command > 0, or opening < threshold) and debounced (AlignConfig.min_run).
#   * adjacent boundary steps form one run; each run gives one cut, placed where the hand
#     moves again: the demos pause while the fingers close or open, and the sub-task that
#     follows starts with that motion. Chunk-wise, the run's chunks cover steps a..b+H-1; the
#     cut is 1 + the last step in there whose own motion is below eps.
#   * a run with no gripper transition that touches the first or last step is not a cut: the
#     hand is at rest before the task starts and after it ends.
#   * eps: 1-D two-means (exact) on log D over all full chunks of the training demos.
#
#   one pick-and-place, H = 6, eps = 1 mm/step (a test checks these cuts):
#   step     0         10        20        30        40        50
#   gripper  ..........#########################.........................   # = closed
#   motion   ==========........=================......==================.   . = still
#   seg(t)             ^^^^                     ^^                      ^   eq. 2, chunk-wise
#   cuts                       |                      |                     motion resumes
#   segment  [pick up the cube][place it on the plate                   ]
#   phase    ppppppppppppppppppPPPPPPPPPPPPPPPPPrrrrrrrrrrrrrrrrrrrrrrrrr   (STEP_PHASES)
#   The last seg(t) run (a chunk past the end, no transition) touches the end: no cut. The
#   cut at 41 ends the place only when another sub-task follows; here the place runs to T.
STEP_PHASES = ("pick", "place", "release", "other")
"""per-step label, int8 index into this: 'place' = in a place segment with the gripper closed
(carrying: the wrist mask's steps); 'release' = in a place segment after the gripper opened"""
PHASE_PLACE = STEP_PHASES.index("place")


def binarise_gripper(signal: np.ndarray, threshold: float, closed_above: bool) -> np.ndarray:
    """(T,) float -> (T,) bool closed. Commands: closed_above=True, threshold 0 (+1 = close).
    Finger opening (m): closed_above=False, threshold e.g. 0.06 (smaller opening = closed)."""
    signal = np.asarray(signal, dtype=np.float64)
    return signal > threshold if closed_above else signal < threshold


def debounce(closed: np.ndarray, min_run: int) -> np.ndarray:
    """(T,) bool -> (T,) bool with no run shorter than min_run (unless it is the only run).

    Left to right, a short run takes its left neighbour's value (the first run takes its right
    neighbour's), which merges it with both neighbours, so a one-step flicker disappears:
        debounce([0,0,0,1,0,0,0,1,1,1,1], 3) -> [0,0,0,0,0,0,0,1,1,1,1]
    """
    out = np.asarray(closed, dtype=bool).copy()
    while True:
        starts = np.flatnonzero(np.r_[True, out[1:] != out[:-1]])        # (R,) run starts
        lengths = np.diff(np.r_[starts, len(out)])                          # (R,)
        short = np.flatnonzero(lengths < min_run)
        if len(starts) <= 1 or len(short) == 0:
            return out
        r = short[0]
        out[starts[r]:starts[r] + lengths[r]] = out[starts[r] - 1] if r > 0 else out[lengths[0]]


def gripper_closed(demo: dict, cfg: AlignConfig) -> np.ndarray:
    """(T,) bool closed, binarised and debounced: the one place that decides 'gripper closed'
    for the aligner and the dataset's wrist mask."""
    if cfg.gripper == "command":
        raw = binarise_gripper(np.asarray(demo["actions"])[:, 6], 0.0, closed_above=True)
    else:
        raw = binarise_gripper(demo["gripper"], cfg.opening_threshold, closed_above=False)
    return debounce(raw, cfg.min_run)


def step_displacement(poses: np.ndarray) -> np.ndarray:
    """(T, 6) poses -> (T,) motion of each action, ||xyz_{t+1} - xyz_t||; 0 for the last step."""
    xyz = np.asarray(poses, dtype=np.float64)[:, :3]
    return np.r_[np.linalg.norm(np.diff(xyz, axis=0), axis=1), 0.0] if len(xyz) else np.zeros(0)


def chunk_displacement(speed: np.ndarray, horizon: int) -> np.ndarray:
    """eq. 2: D(A_t) = 1/H * sum_{i=1}^{H-1} ||p_{t+i} - p_{t+i-1}|| for every t, (T,) -> (T,).

    speed[t] = ||p_{t+1} - p_t|| (step_displacement), so the sum is speed[t .. t+H-2]; a chunk
    past the end sees zero motion (the last pose repeated). Divided by H, as the paper writes it.
    """
    T = len(speed)
    c = np.r_[0.0, np.cumsum(speed)]                                       # (T+1,)
    t = np.arange(T)
    return (c[np.minimum(t + horizon - 1, T)] - c[t]) / horizon


@dataclass(frozen=True)
class EpsFit:
    """The displacement threshold and how it was found (cluster centres in m/step)."""

    eps: float
    source: str                      # 'two-means on log D' or 'given'
    still: float = float("nan")      # centre of the low cluster, exp of its mean log D
    moving: float = float("nan")     # centre of the high cluster
    n_still: int = 0                 # chunks in the low cluster
    n_moving: int = 0                # chunks in the high cluster
    separation: float = float("nan")  # between-cluster share of var(log D); near 1 = bimodal

    def __str__(self) -> str:
        if self.source == "given":
            return f"eps = {self.eps:.3g} m/step (given)"
        return (f"eps = {self.eps:.3g} m/step ({self.source} over {self.n_still + self.n_moving}"
                f" chunks: still centre {self.still:.3g}, moving centre {self.moving:.3g} "
                f"m/step, {self.n_still} still / {self.n_moving} moving, separation "
                f"{self.separation:.2f})")


def two_means_1d(x: np.ndarray) -> tuple[float, float, float, int, float]:
    """Exact 2-means of 1-D data: (threshold, low mean, high mean, n low, separation).

    Sort, try every split between distinct values with prefix sums, keep the least within-cluster
    squared error; the threshold is the midpoint of the two means.
    """
    x = np.sort(np.asarray(x, dtype=np.float64))
    n = len(x)
    check(n >= 2 and x[0] != x[-1], "two-means", f"needs two distinct values, got {n} value(s)")
    c, c2 = np.cumsum(x), np.cumsum(x * x)
    k = np.arange(1, n)                                   # size of the low cluster
    sse = (c2[k - 1] - c[k - 1] ** 2 / k) + (c2[-1] - c2[k - 1] - (c[-1] - c[k - 1]) ** 2 / (n - k))
    sse[x[k - 1] == x[k]] = np.inf                        # never split equal values
    best = int(np.argmin(sse))
    n_lo = best + 1
    lo, hi = c[n_lo - 1] / n_lo, (c[-1] - c[n_lo - 1]) / (n - n_lo)
    total = c2[-1] - c[-1] ** 2 / n
    return (lo + hi) / 2, lo, hi, n_lo, float(1 - sse[best] / total)


def fit_eps(displacements: list[np.ndarray], d_floor: float = 1e-4) -> EpsFit:
    """eps by two-means on log(max(D, d_floor)) over the chunks given (sec. 3.2.1: 'eps is
    determined via clustering on the training trajectories'). Pass full chunks only."""
    d = np.concatenate([np.ravel(x) for x in displacements] or [np.zeros(0)])
    d = d[np.isfinite(d)]
    check(len(d) >= 2 and d.min() != d.max(), f"fitting eps on {len(d)} chunk(s)",
          "the demos hold no pause and motion to tell apart; pass --eps")
    thr, lo, hi, n_lo, sep = two_means_1d(np.log(np.maximum(d, d_floor)))
    return EpsFit(float(np.exp(thr)), "two-means on log D", float(np.exp(lo)), float(np.exp(hi)),
                  n_lo, len(d) - n_lo, sep)


@dataclass(frozen=True)
class Cut:
    """One sub-task boundary candidate: a merged run of seg(t) = True."""

    step: int              # first step of what follows (where the hand moves again)
    kind: str              # 'close' / 'open' (the run holds that transition), 'still', 'mixed'
    run: tuple[int, int]   # first and last t of the run, inclusive


def find_cuts(closed: np.ndarray, speed: np.ndarray, disp: np.ndarray, eps: float,
              horizon: int) -> list[Cut]:
    """eq. 2 boundaries -> cuts. closed (T,) bool, speed (T,) m/step, disp = D(A_t) (T,)."""
    T = len(closed)
    trans = np.r_[False, closed[1:] != closed[:-1]]                       # (T,) g_t != g_{t-1}
    seg = trans | (disp < eps)                                              # (T,) eq. 2
    edges = np.flatnonzero(np.diff(np.r_[0, seg.astype(np.int8), 0]))      # run starts / ends+1
    cuts = []
    for a, b in zip(edges[0::2], edges[1::2] - 1):
        flips = np.flatnonzero(trans[a:b + 1]) + a
        if len(flips) == 0 and (a == 0 or b == T - 1):
            continue                           # at rest before the task starts / after it ends
        kinds = {"close" if closed[t] else "open" for t in flips}
        kind = "still" if not kinds else kinds.pop() if len(kinds) == 1 else "mixed"
        start = int(flips[-1]) if len(flips) else int(a)
        hi = min(int(b) + horizon - 1, T - 2)            # last step the run's chunks cover
        still = np.flatnonzero(speed[start:hi + 1] < eps)
        step = start + int(still[-1]) + 1 if len(still) else (start if len(flips) else int(b) + 1)
        cuts.append(Cut(step, kind, (int(a), int(b))))
    return cuts


_KIND_OF_VERB = {**{v: "pick" for v in _PICK_VERBS}, **{v: "place" for v in _PLACE_VERBS}}


def subtask_kind(subtask: str) -> str:
    """'pick' (ends at a gripper closing), 'place' (ends at an opening) or 'other' (a pause)."""
    words = subtask.split()
    return _KIND_OF_VERB.get(words[0] if words else "", "other")


@dataclass(frozen=True)
class Segment:
    """One sub-task's stretch of a demo: steps start .. end-1."""

    instruction: str   # the sub-instruction this stretch is paired with
    start: int
    end: int
    phase: str         # 'pick', 'place' or 'other' (subtask_kind of the instruction)


def align_subtasks(subtasks: list[str], cuts: list[Cut], T: int) -> tuple[list[Segment], str]:
    """Match N sub-instructions to the cuts of a T-step demo -> (segments, '') or ([], reason).

    A pick ends at the next 'close' cut, a place at the next 'open' cut; the gripper cuts must
    match the picks and places one to one, in order, or the demo is left out (a regrasp, a
    missed release, a wrong decomposition: never aligned silently wrong). Another sub-task ends
    at a 'still' cut between its neighbours; with several candidates the longest pauses win
    (ties: earliest). The last sub-task runs to the end of the demo, but still needs its event.
    """
    kinds = [subtask_kind(s) for s in subtasks]
    event = {"pick": "close", "place": "open"}
    grip = [c for c in cuts if c.kind != "still"]
    want = [event[k] for k in kinds if k in event]
    have = [c.kind for c in grip]
    if have != want:
        return [], (f"gripper events [{', '.join(have) or 'none'}] do not match sub-tasks "
                    f"[{', '.join(kinds)}]")
    ends: list[int | None] = [None] * len(subtasks)
    g = iter(grip)
    grip_of: dict[int, Cut] = {}
    for i, k in enumerate(kinds):
        if k in event:
            grip_of[i] = next(g)
            ends[i] = grip_of[i].step
    i = 0
    while i < len(subtasks) - 1:            # blocks of 'other' sub-tasks needing a cut each
        if kinds[i] in event:
            i += 1
            continue
        j = i
        while j < len(subtasks) - 1 and kinds[j] not in event:
            j += 1                            # i..j-1 need cuts; j is a gripper one or the last
        lo = ends[i - 1] if i > 0 else 0
        hi = grip_of[j].run[0] if j in grip_of else T
        cand = [c for c in cuts if c.kind == "still" and lo < c.step <= hi]
        if len(cand) < j - i:
            return [], (f"sub-tasks {i}..{j - 1} ({', '.join(subtasks[i:j])}) need {j - i} "
                        f"pause(s) between steps {lo} and {hi}, found {len(cand)}")
        chosen = sorted(sorted(cand, key=lambda c: (-(c.run[1] - c.run[0]), c.step))[:j - i],
                        key=lambda c: c.step)
        for n, c in enumerate(chosen):
            ends[i + n] = c.step
        i = j
    ends[-1] = T
    starts = [0] + ends[:-1]
    for n, (s, e) in enumerate(zip(starts, ends)):
        if not s < e:
            return [], f"sub-task {n} ({subtasks[n]}) would be empty (steps {s}..{e})"
    return [Segment(t, s, e, k) for t, s, e, k in zip(subtasks, starts, ends, kinds)], ""


def step_phases(segments: list[Segment], closed: np.ndarray) -> np.ndarray:
    """Per-step label (T,) int8, index into STEP_PHASES, from segments and the gripper state."""
    phase = np.zeros(len(closed), dtype=np.int8)
    for s in segments:
        if s.phase == "place":   # carrying while closed, releasing once open (sec. 3.3)
            phase[s.start:s.end] = np.where(closed[s.start:s.end], PHASE_PLACE,
                                            STEP_PHASES.index("release"))
        else:
            phase[s.start:s.end] = STEP_PHASES.index(s.phase)
    return phase


@dataclass
class Alignment:
    """One demo cut into sub-task segments, or left out (segments == [], reason says why)."""

    subtasks: list[str]       # the sub-instructions the demo was aligned to
    closed: np.ndarray        # (T,) bool, the gripper state g used for the cuts
    speed: np.ndarray         # (T,) m/step, ||p_{t+1} - p_t||
    disp: np.ndarray          # (T,) m/step, D(A_t) of eq. 2
    cuts: list[Cut]           # every boundary run found, used or not
    segments: list[Segment]   # one per sub-task, in order, covering 0..T; empty when left out
    phase: np.ndarray | None  # (T,) int8 index into STEP_PHASES; None when left out
    reason: str = ""          # why the demo was left out of the sub-task set; '' when aligned

    @property
    def ok(self) -> bool:
        return not self.reason


def demo_problem(demo: dict, min_steps: int) -> str:
    """Why a demo cannot be used ('' if it can): fewer than min_steps steps, NaN/inf arrays."""
    T = len(demo["actions"])
    if T == 0:
        return "empty demo (0 steps)"
    if T < min_steps:
        return f"too short: {T} steps < H = {min_steps}"
    for key in ("ee_pose", "gripper", "actions"):
        bad = np.flatnonzero(~np.isfinite(np.asarray(demo[key], np.float64).reshape(T, -1)).all(1))
        if len(bad):
            return f"NaN/inf in {key} at {len(bad)} step(s), first {int(bad[0])}"
    return ""


def align_demo(demo: dict, subtasks: list[str] | None, eps: float, cfg: AlignConfig) -> Alignment:
    """Cut one demo (a dict of the demo format) into the segments of its sub-instructions."""
    problem = demo_problem(demo, cfg.disp_horizon) if subtasks else "no usable instruction"
    if problem:
        empty = np.zeros(0)
        return Alignment(list(subtasks or []), empty.astype(bool), empty, empty, [], [], None,
                         problem)
    closed = gripper_closed(demo, cfg)                                     # (T,) bool
    speed = step_displacement(demo["ee_pose"])                           # (T,)
    disp = chunk_displacement(speed, cfg.disp_horizon)                     # (T,) D(A_t)
    cuts = find_cuts(closed, speed, disp, eps, cfg.disp_horizon)
    segments, reason = align_subtasks(subtasks, cuts, len(closed))
    phase = step_phases(segments, closed) if segments else None
    return Alignment(list(subtasks), closed, speed, disp, cuts, segments, phase, reason)


def decompose_demos(demos: list[dict], decomposer: Decomposer) -> list[list[str] | None]:
    """Sub-instructions per demo from meta['instruction'], each distinct instruction decomposed
    once; None for a demo whose instruction is missing, empty or not a string."""
    memo: dict[str, list[str]] = {}
    out: list[list[str] | None] = []
    for d in demos:
        instr = d.get("meta", {}).get("instruction")
        if not (isinstance(instr, str) and instr.strip()):
            out.append(None)
            continue
        key = check_instruction(instr)
        if key not in memo:
            memo[key] = decomposer.decompose(key)
        out.append(memo[key])
    return out


def align_demos(demos: list[dict], subtasks: list[list[str] | None],
                cfg: AlignConfig) -> tuple[list[Alignment], EpsFit]:
    """Fit eps on all usable demos (unless cfg.eps is given), then align each one."""
    if cfg.eps is not None:
        fit = EpsFit(cfg.eps, "given")
    else:
        disps = [chunk_displacement(step_displacement(d["ee_pose"]), cfg.disp_horizon)
                 for d in demos if not demo_problem(d, cfg.disp_horizon)]
        fit = fit_eps([x[:len(x) - cfg.disp_horizon + 1] for x in disps])  # full chunks only
    return [align_demo(d, s, fit.eps, cfg) for d, s in zip(demos, subtasks)], fit


# ==============================================================================================
# Datasets (sec. 3.2.2: D_full and D_sub) and the mixed sampler
# ==============================================================================================
# Every image of every demo is stored once, concatenated over demos: third / wrist are uint8
# (M, S, S, 3). A sample is one row of five integers, never a copy of an image:
#     samples[n] = (step, end, instr, mask, is_sub)
#       step   global index of the observation step t
#       end    global step where the chunk's source stops: the episode end for a full-demo
#              sample, the segment end for a sub-task sample
#       instr  index into instructions (full instructions and sub-instructions together)
#       mask   1 if step t is in a place phase (wrist view hidden, sec. 3.3)
#       is_sub 1 for a sub-task sample
# The action chunk A_t = actions[t .. t+H-1]. Where it crosses `end`, the missing steps are
# zero motion with the last gripper command before `end`. So a sub-task sample teaches "finish
# this sub-task and stop": it never shows the next sub-task's motion (e.g. toward a target the
# pick instruction does not name). Past the episode end the same padding means "stay put".
#
#   full demo   |t ------------------------------------------------------------ T|
#   sub-tasks   |pick up X ------ end|place it on Y -------------------------- T|
#   chunk at t=end-3, H=8:  a a a 0 0 0 0 0     (0 = zero motion, the last gripper command)
SAMPLE_STEP, SAMPLE_END, SAMPLE_INSTR, SAMPLE_MASK, SAMPLE_IS_SUB = range(5)
STATE_DIM = ACTION_DIM = 7
GRIPPER_DIM = 6  # action dimension left unnormalised: the command is already -1 / +1


def demo_state(demo: dict) -> np.ndarray:
    """(T, 7) float32 state q_t = ee_pose (xyz m, rpy rad) + finger opening (m)."""
    return np.concatenate([np.asarray(demo["ee_pose"], np.float32),
                           np.asarray(demo["gripper"], np.float32)[:, None]], axis=1)


def compute_norm_stats(state: np.ndarray, actions: np.ndarray) -> dict:
    """Mean / std of states (M, 7) and actions (M, 7) as plain lists, for the checkpoint.

    x_norm = (x - mean) / std. The gripper action keeps mean 0, std 1 (it is already -1/+1); a
    std below 1e-6 (a constant dimension) is set to 1. Plain lists load with weights_only=True.
    """
    def mean_std(x):
        x = np.asarray(x, dtype=np.float64)
        std = x.std(axis=0)
        return x.mean(axis=0), np.where(std < 1e-6, 1.0, std)
    s_mean, s_std = mean_std(state)
    a_mean, a_std = mean_std(actions)
    a_mean[GRIPPER_DIM], a_std[GRIPPER_DIM] = 0.0, 1.0
    return {"format": 1, "state_mean": s_mean.tolist(), "state_std": s_std.tolist(),
            "action_mean": a_mean.tolist(), "action_std": a_std.tolist()}


def normalise(x: np.ndarray, stats: dict, kind: str) -> np.ndarray:
    """(..., 7) -> (..., 7) float32, kind 'state' or 'action': (x - mean) / std."""
    mean = np.asarray(stats[f"{kind}_mean"], np.float32)
    std = np.asarray(stats[f"{kind}_std"], np.float32)
    return ((np.asarray(x, np.float32) - mean) / std).astype(np.float32)


def unnormalise(x: np.ndarray, stats: dict, kind: str) -> np.ndarray:
    """Inverse of normalise: policy output -> robot units."""
    mean = np.asarray(stats[f"{kind}_mean"], np.float32)
    std = np.asarray(stats[f"{kind}_std"], np.float32)
    return np.asarray(x, np.float32) * std + mean


def gather_chunks(actions: np.ndarray, steps: np.ndarray, ends: np.ndarray,
                  horizon: int) -> np.ndarray:
    """Action chunks A_t with padding past `end`: actions (M, 7), steps / ends (B,) -> (B, H, 7).

    Indices past end-1 are clipped to end-1, which repeats the last gripper command, and their
    motion dimensions are set to zero: 'stop here, keep the gripper as it is'.
    """
    idx = steps[:, None] + np.arange(horizon)[None, :]                     # (B, H)
    past = idx >= ends[:, None]                                             # (B, H)
    chunk = actions[np.minimum(idx, ends[:, None] - 1)].copy()              # (B, H, 7)
    chunk[..., :GRIPPER_DIM][past] = 0.0
    return chunk


@dataclass
class DemoDataset:
    """Full-demo and sub-task samples over images stored once (see the comment above)."""

    third: np.ndarray          # uint8 (M, S, S, 3) third-person images of all demos
    wrist: np.ndarray          # uint8 (M, S, S, 3) wrist images
    state: np.ndarray          # float32 (M, 7) raw state (demo_state)
    actions: np.ndarray        # float32 (M, 7) raw actions
    mask: np.ndarray           # bool (M,) place phase (or gripper closed, for left-out demos)
    episodes: np.ndarray       # int64 (E, 2) [start, end) global steps of each kept demo
    samples: np.ndarray        # int64 (n, 5) rows (step, end, instr, mask, is_sub)
    instructions: list[str]    # unique instruction strings, indexed by samples[:, SAMPLE_INSTR]
    stats: dict                # normalisation statistics, stored in the checkpoint
    horizon: int               # H, the action chunk length
    dropped: list[tuple[int, str]]   # (demo index, reason) of demos not in the dataset at all
    left_out: list[tuple[int, str]]  # (demo index, reason) of kept demos without sub-tasks
    segment: np.ndarray | None = None  # int8 (M,) sub-task index k of each step, -1 if none
    recombined: dict | None = None   # (full instr id, k) -> int64 ids of recombinations (below)
    phrases: dict | None = None      # instr id -> (pick, place) phrases, one pick and one place

    @property
    def full_ids(self) -> np.ndarray:
        return np.flatnonzero(self.samples[:, SAMPLE_IS_SUB] == 0)

    @property
    def sub_ids(self) -> np.ndarray:
        return np.flatnonzero(self.samples[:, SAMPLE_IS_SUB] == 1)

    def __len__(self) -> int:
        return len(self.samples)


def build_dataset(demos: list[dict], alignments: list[Alignment], horizon: int,
                  align: AlignConfig | None = None, recombine: str | None = None) -> DemoDataset:
    """D_full and D_sub from demos and their alignments (align_demos); with recombine ('suite'
    or 'train', TrainConfig.recombine_pairs), also each full instruction's recombinations per
    sub-task (recombinations, below); the phrases of
    every instruction of one pick and one place, which rephrasings (below) reads.

    Demos that are empty, hold NaN/inf or have no usable instruction are dropped (.dropped);
    demos the aligner left out keep their full-demo samples (.left_out). The images are
    copied once.
    """
    keep, dropped = [], []
    for i, d in enumerate(demos):
        instr = d.get("meta", {}).get("instruction")
        usable = isinstance(instr, str) and instr.strip()
        problem = demo_problem(d, 1) or ("" if usable else "no usable instruction in meta")
        if problem:
            dropped.append((i, problem))
        else:
            keep.append(i)
    check(bool(keep), f"no usable demo among {len(demos)}",
          "; ".join(f"demo {i}: {r}" for i, r in dropped[:5]))
    shape = demos[keep[0]]["third"].shape[1:]
    for i in keep:
        for key in ("third", "wrist"):
            check(demos[i][key].shape[1:] == shape, f"demo {i} has {key} images "
                  f"{demos[i][key].shape[1:]}", f"demo {keep[0]} has {shape}; use one image size")
    lengths = [len(demos[i]["actions"]) for i in keep]
    M = sum(lengths)
    third = np.empty((M, *shape), np.uint8)                                # (M, S, S, 3)
    wrist = np.empty((M, *shape), np.uint8)                                # (M, S, S, 3)
    state = np.empty((M, STATE_DIM), np.float32)                           # (M, 7)
    actions = np.empty((M, ACTION_DIM), np.float32)                        # (M, 7)
    mask = np.empty(M, bool)                                               # (M,)
    segment = np.full(M, -1, np.int8)                                      # (M,)
    kept = [demos[i] for i in keep], [alignments[i] for i in keep]
    pick_place = pick_place_phrases(*kept)
    alternatives = recombinations(*kept, recombine) if recombine else {}
    recombined: dict[tuple[int, int], np.ndarray] = {}
    phrases: dict[int, tuple[str, str]] = {}
    vocab: dict[str, int] = {}
    rows, episodes, left_out = [], [], []
    offset = 0
    for i, T in zip(keep, lengths):
        d, al = demos[i], alignments[i]
        sl = slice(offset, offset + T)
        third[sl], wrist[sl] = d["third"], d["wrist"]
        state[sl], actions[sl] = demo_state(d), d["actions"]
        if al.ok:
            mask[sl] = al.phase == PHASE_PLACE
        else:
            left_out.append((i, al.reason))
            mask[sl] = gripper_closed(d, align or AlignConfig())
        t = np.arange(offset, offset + T)                                  # (T,) global steps
        full = check_instruction(d["meta"]["instruction"])
        full_id = vocab.setdefault(full, len(vocab))
        if full in pick_place:
            phrases[full_id] = pick_place[full][1:]
        rows.append(np.stack([t, np.full(T, offset + T), np.full(T, full_id), mask[sl],
                              np.zeros(T)], axis=1))
        for k, s in enumerate(al.segments if al.ok else []):
            ts = np.arange(offset + s.start, offset + s.end)
            segment[ts] = k
            alts = alternatives.get(full, {}).get(k, {})
            if alts:
                recombined[full_id, k] = np.array([vocab.setdefault(a, len(vocab)) for a in alts])
                phrases.update({vocab[a]: p for a, p in alts.items()})
            sub_id = vocab.setdefault(s.instruction, len(vocab))
            rows.append(np.stack([ts, np.full(len(ts), offset + s.end), np.full(len(ts), sub_id),
                                  mask[ts], np.ones(len(ts))], axis=1))
        episodes.append((offset, offset + T))
        offset += T
    samples = np.concatenate(rows).astype(np.int64)                        # (n, 5)
    return DemoDataset(third, wrist, state, actions, mask, np.array(episodes, np.int64), samples,
                       list(vocab), compute_norm_stats(state, actions), horizon, dropped, left_out,
                       segment, recombined, phrases)


# "At each training step, mini-batches are sampled from D_full and D_sub with a fixed ratio":
# every batch holds exactly n_sub = round(r * B) sub-task samples (Python's round: half to even)
# and B - n_sub full-demo samples. Each pool is walked in a fresh random permutation per pass,
# so every sample is seen once per pass of its pool; r = 0 and r = 1 are the ablation's ends.
#
# Batch contract (what collate returns; model_inputs turns it into the model's inputs):
#   third       torch.uint8   (B, S, S, 3)  third-person image at step t
#   wrist       torch.uint8   (B, S, S, 3)  wrist image at step t
#   state       numpy float32 (B, 7)        raw state q_t (model_inputs normalises it)
#   instr       torch.int64   (B,)          index into dataset.instructions
#   actions     torch.float32 (B, H, 7)     normalised chunk A_t, gripper dim raw (-1 / +1)
#   mask_wrist  torch.bool    (B,)          t is in a place phase: the wrist view may be hidden
#   is_sub      torch.bool    (B,)          sub-task sample (sub-instruction, segment chunk)
class MixedSampler:
    """Yields (B,) rows of dataset.samples: round(r * B) from sub_ids, the rest from full_ids."""

    def __init__(self, full_ids: np.ndarray, sub_ids: np.ndarray, batch_size: int, ratio: float,
                 rng: np.random.Generator):
        self.n_sub = round(ratio * batch_size)
        self.n_full = batch_size - self.n_sub
        check(not self.n_sub or len(sub_ids) > 0, f"--sub-ratio {ratio}",
              "there are no sub-task samples (the aligner left every demo out); use 0")
        check(not self.n_full or len(full_ids) > 0, f"--sub-ratio {ratio}",
              "there are no full-demo samples; use 1")
        self.rng = rng
        self.pools = {"sub": [np.asarray(sub_ids, np.int64), np.zeros(0, np.int64)],
                      "full": [np.asarray(full_ids, np.int64), np.zeros(0, np.int64)]}

    def _draw(self, pool: str, k: int) -> np.ndarray:
        ids, left = self.pools[pool]          # left: the unseen rest of the current pass
        out = []
        while k > 0:
            if len(left) == 0:
                left = self.rng.permutation(ids)
            out.append(left[:k])
            k -= len(out[-1])
            left = left[len(out[-1]):]
        self.pools[pool][1] = left
        return np.concatenate(out) if out else np.zeros(0, np.int64)

    def next_batch(self) -> np.ndarray:
        """(B,) int64: the sub-task rows first, then the full-demo rows."""
        return np.concatenate([self._draw("sub", self.n_sub), self._draw("full", self.n_full)])


def collate(ds: DemoDataset, rows: np.ndarray) -> dict:
    """Sample rows (B,) -> the batch of the contract above; images copied for B rows only."""
    s = ds.samples[np.asarray(rows, np.int64)]                             # (B, 5)
    steps, ends = s[:, SAMPLE_STEP], s[:, SAMPLE_END]
    chunk = gather_chunks(ds.actions, steps, ends, ds.horizon)             # (B, H, 7) raw
    return {
        "third": torch.from_numpy(ds.third[steps]),                        # (B, S, S, 3) uint8
        "wrist": torch.from_numpy(ds.wrist[steps]),                        # (B, S, S, 3) uint8
        "state": ds.state[steps],                                          # (B, 7) raw
        "instr": torch.from_numpy(s[:, SAMPLE_INSTR].copy()),              # (B,) int64
        "actions": torch.from_numpy(normalise(chunk, ds.stats, "action")),  # (B, H, 7)
        "mask_wrist": torch.from_numpy(s[:, SAMPLE_MASK] == 1),            # (B,) bool
        "is_sub": torch.from_numpy(s[:, SAMPLE_IS_SUB] == 1),              # (B,) bool
    }


# ==============================================================================================
# Model (sec. 3.2.2 and 3.3): a pi0.5-style VLA with a DiT flow-matching head
# ==============================================================================================
# Shapes of this section (with the legend at the top):
#   Ni image tokens per camera (1 keypoint token + G*G pooled tokens; 5 by default)
#   Nt text tokens = 1 summary token + L words
#   Np prefix tokens = Ni (third) + Ni (wrist) + Nt (text) + 1 (state)
#   nh attention heads, hd head dim
#
# Inputs (model_inputs makes the first four from observations; training adds the last two):
#   third, wrist  uint8   (B, S, S, 3)   RGB
#   state         float32 (B, Q)         normalised
#   tokens        int64   (B, L)         0 = PAD, 1 = UNK, from Tokenizer.encode
#   actions       float32 (B, H, D)      normalised, only for flow_loss
#   mask_wrist    bool    (B,)           True = hide every wrist token (sec. 3.3); training only
#
# Token layout and attention mask (rows = queries, columns = keys; 1 = may attend):
#
#                         |<---------- prefix, computed once per chunk ---------->|<- suffix ->|
#   keys ->               third x Ni   wrist x Ni   summary  words x L    state    actions x H
#   queries
#   third   (trunk)           1            w           1        t          .          .
#   wrist   (trunk)           1            w           1        t          .          .
#   text    (trunk)           1            w           1        t          .          .
#   actions (DiT, K times)    1            w           1        t          1          1
#
#   w = 1, or 0 in EVERY layer (trunk and head) for a sample with mask_wrist = True
#   t = 1 for a real word, 0 for PAD          . = never attended (the prefix never sees the
#   suffix, as in pi0's prefix-LM mask, which is what lets the prefix be computed once)
#
#   The state token is a plain embedding appended to the prefix outputs; only the head reads it.
#   Third-person and summary tokens are always 1 in every row, so no softmax row is ever empty
#   and no NaN can appear, whatever the mask and padding.
#
# Where wrist pixels could leak, and why they don't when mask_wrist is set:
#   * as keys/values: cut by the boolean key mask above in every attention (exact zeros);
#   * as queries: wrist rows of the trunk still compute outputs, but nothing reads them - no
#     pooling over prefix tokens, and the head only reads them as (masked) keys;
#   * through FiLM: the CNNs are conditioned on the words and the state, never on a camera;
#   * through normalisation: GroupNorm / LayerNorm act within one image / one token, never
#     across tokens or samples (no BatchNorm).
#   The test test_model_wrist_mask_is_exact checks this with torch.equal.
#
# Flow matching convention (the paper's, which is also the pi0 paper's; openpi's code and
# LeRobot flip it and integrate from t=1 down to t=0):
#   tau = 0 is pure noise, tau = 1 is data
#   x_tau = tau * A + (1 - tau) * eps,  eps ~ N(0, I)                                   (Sec. 3.2.2)
#   target velocity u = d x_tau / d tau = A - eps
#   loss  = E_tau || V(phi, x_tau, q) - (A - eps) ||^2                                 (eq. 3)
#   sample: x_0 ~ N(0, I);  x_{tau + 1/K} = x_tau + 1/K * V(phi, x_tau, q), K steps    (eq. 4)
#   tau ~ p(tau) = Beta((s - tau)/s; 1.5, 1), s = 0.999, as in the pi0 paper: density
#   ~ (1 - tau/s)^0.5, highest at the noisy end, where the velocity E[A | observation] - eps must
#   be read from the observation; tau <= s because the sampler never queries V above 1 - 1/K.
PAD_ID, UNK_ID = 0, 1
_SPECIALS = ("<pad>", "<unk>")
_WORD_RE = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")  # runs of letters/digits, or one punctuation mark


class Tokenizer:
    """Lower-case word-level tokenizer; ids 0 = <pad>, 1 = <unk>, then words in sorted order.
    The vocabulary is every word of the training texts, kept in the checkpoint.

    >>> tok = Tokenizer.build(["Put the bowl on the plate.", "pick up the bowl"])
    >>> tok.split("Put the bowl, then stop!")
    ['put', 'the', 'bowl', ',', 'then', 'stop', '!']
    >>> tok.encode(["put the bowl", "the cup"]).tolist()   # 'cup' unknown -> 1, PAD -> 0
    [[7, 8, 3], [8, 1, 0]]
    """

    def __init__(self, vocab: list[str]):
        check(tuple(vocab[:2]) == _SPECIALS and len(set(vocab)) == len(vocab), "vocabulary",
              f"must start with {_SPECIALS} and hold no duplicates (Tokenizer.build)")
        self.vocab = list(vocab)
        self.ids = {w: i for i, w in enumerate(self.vocab)}

    @staticmethod
    def split(text: str) -> list[str]:
        """Lower-case and split into words and single punctuation marks."""
        return _WORD_RE.findall(text.lower())

    @classmethod
    def build(cls, texts: list[str]) -> "Tokenizer":
        return cls([*_SPECIALS, *sorted({w for t in texts for w in cls.split(t)})])

    def __len__(self) -> int:
        return len(self.vocab)

    def encode(self, texts: list[str], length: int | None = None) -> torch.Tensor:
        """(B,) strings -> int64 (B, L), right-padded with PAD; L = longest text, or `length`."""
        rows = [[self.ids.get(w, UNK_ID) for w in self.split(t)] for t in texts]
        longest = max([len(r) for r in rows] + [1])  # at least one column, even for ""
        check(length is None or longest <= length, f"an instruction of {longest} words",
              f"the model reads at most {length}")
        out = torch.full((len(rows), length or longest), PAD_ID, dtype=torch.long)  # (B, L)
        for i, r in enumerate(rows):
            out[i, :len(r)] = torch.tensor(r, dtype=torch.long)
        return out

    def decode(self, ids: torch.Tensor) -> list[str]:
        """int64 (B, L) -> strings joined by spaces, PAD dropped (punctuation stays split)."""
        return [" ".join(self.vocab[i] for i in row if i != PAD_ID) for row in ids.tolist()]


def policy_state(state: torch.Tensor, proprio: str) -> torch.Tensor:
    """(B, 7) normalised state -> what the policy sees: with 'height', the ee pose is zeroed but
    its z ('gripper' zeroes z too). In a fixed layout the whole pose time-stamps a demo, and a
    policy that sees it replays the demo instead of acting on the images; the height alone tells
    when a lift is done (README, "Design choices")."""
    if proprio == "full":
        return state
    keep = torch.zeros(state.shape[-1], dtype=state.dtype, device=state.device)
    keep[-1] = 1.0                                                         # the finger opening
    keep[2] = float(proprio == "height")                                   # the ee height
    return state * keep


def split_heads(x: torch.Tensor, n: int, nh: int) -> tuple[torch.Tensor, ...]:
    """(B, N, n*nh*hd) -> n tensors (B, nh, N, hd): e.g. n = 3 for a fused q, k, v projection."""
    B, N, W = x.shape
    return x.view(B, N, n, nh, W // (n * nh)).permute(2, 0, 3, 1, 4).unbind(0)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(B, nh, N, hd) -> (B, N, nh*hd)"""
    B, nh, N, hd = x.shape
    return x.transpose(1, 2).reshape(B, N, nh * hd)


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
           key_mask: torch.Tensor) -> torch.Tensor:
    """Softmax attention with a boolean key mask (True = may attend): q (B, nh, Nq, hd), k and v
    (B, nh, Nk, hd), key_mask (B, 1, 1, Nk) -> (B, nh, Nq, hd); a masked key gets weight 0."""
    return F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask)


def attention_weights(q: torch.Tensor, k: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
    """The weights attend() uses, explicitly: softmax(q k^T / sqrt(hd)) -> (B, nh, Nq, Nk)."""
    scores = (q @ k.transpose(-2, -1)) * q.shape[-1] ** -0.5               # (B, nh, Nq, Nk)
    return scores.masked_fill(~key_mask, float("-inf")).softmax(-1)


class MLP(nn.Sequential):
    def __init__(self, width: int, ratio: int):
        super().__init__(nn.Linear(width, ratio * width), nn.GELU(approximate="tanh"),
                         nn.Linear(ratio * width, width))


class Block(nn.Module):
    """Pre-LN bidirectional transformer block (text encoder and prefix trunk)."""

    def __init__(self, width: int, heads: int, mlp_ratio: int):
        super().__init__()
        self.heads = heads
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv, self.proj = nn.Linear(width, 3 * width), nn.Linear(width, width)
        self.mlp = MLP(width, mlp_ratio)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        """x (B, N, C), key_mask (B, 1, 1, N) -> (B, N, C)"""
        q, k, v = split_heads(self.qkv(self.norm1(x)), 3, self.heads)  # 3 x (B, nh, N, hd)
        x = x + self.proj(merge_heads(attend(q, k, v, key_mask)))  # (B, N, C)
        return x + self.mlp(self.norm2(x))  # (B, N, C)


class TextEncoder(nn.Module):
    """Word embeddings + text_depth transformer layers over the words alone. A learned summary
    token is prepended, so even an all-PAD row has one valid key (no NaN)."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        C = cfg.width
        self.embed = nn.Embedding(cfg.vocab_size, C, padding_idx=PAD_ID)
        self.pos = nn.Parameter(torch.randn(cfg.max_text_len, C) * 0.02)
        self.summary = nn.Parameter(torch.randn(1, 1, C) * 0.02)
        self.blocks = nn.ModuleList(Block(C, cfg.heads, cfg.mlp_ratio)
                                    for _ in range(cfg.text_depth))

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens (B, L) -> text (B, Nt, C), valid (B, Nt) bool"""
        B, L = tokens.shape
        words = self.embed(tokens) + self.pos[:L]  # (B, L, C)
        x = torch.cat([self.summary.expand(B, -1, -1), words], dim=1)  # (B, Nt, C)
        valid = torch.cat([tokens.new_ones(B, 1, dtype=torch.bool), tokens != PAD_ID], 1)  # (B, Nt)
        for blk in self.blocks:
            x = blk(x, valid[:, None, None, :])  # (B, Nt, C)
        return x, valid


class FiLMReader(nn.Module):
    """The instruction vector that FiLM-conditions the cameras, read from the words by one
    attention whose query is the state (the finger opening, by default): the open hand can read
    the object's words and the closed hand the target's. A mean over words would be one vector
    per instruction, new for every new (object, target) pair (README, "Design choices")."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        C, self.heads = cfg.width, cfg.heads
        self.query = nn.Linear(cfg.state_dim, C)  # its bias is the state-independent query
        self.norm = nn.LayerNorm(C)
        self.kv = nn.Linear(C, 2 * C)

    def forward(self, text: torch.Tensor, valid: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """text (B, Nt, C), valid (B, Nt) bool, state (B, Q) -> FiLM input (B, C)"""
        (q,) = split_heads(self.query(state)[:, None], 1, self.heads)  # (B, nh, 1, hd)
        k, v = split_heads(self.kv(self.norm(text)), 2, self.heads)  # 2 x (B, nh, Nt, hd)
        return merge_heads(attend(q, k, v, valid[:, None, None, :]))[:, 0]  # (B, C)


class SpatialSoftmax(nn.Module):
    """Feature map -> expected (x, y) of `keypoints` learned heat maps (Levine et al. 2016)."""

    def __init__(self, channels: int, keypoints: int):
        super().__init__()
        self.to_maps = nn.Conv2d(channels, keypoints, 1)
        self.log_temp = nn.Parameter(torch.zeros(()))  # learned softmax temperature

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        """f (B, c, h, w) -> (B, 2 * keypoints), coordinates in [-1, 1]"""
        B, _, h, w = f.shape
        m = self.to_maps(f).flatten(2)  # (B, K, h*w)
        p = (m / self.log_temp.exp()).softmax(-1)  # (B, K, h*w)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, device=f.device, dtype=f.dtype),
                                torch.linspace(-1, 1, w, device=f.device, dtype=f.dtype),
                                indexing="ij")
        grid = torch.stack([xs.flatten(), ys.flatten()], dim=-1)  # (h*w, 2)
        return (p @ grid).flatten(1)  # (B, 2K)


class FiLMCameraEncoder(nn.Module):
    """Small CNN for one camera; FiLM after every block, conditioned on words and state only.

    FiLM (Perez et al. 2018, as in RT-1): gamma, beta = Linear(instruction vector) per block,
    h = relu(GroupNorm(conv(h)) * (1 + gamma) + beta), so the words select the image features
    before any attention. gamma = beta = 0 at init (identity FiLM).
    """

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        chans = (3, *cfg.cnn_channels)
        self.convs = nn.ModuleList(nn.Conv2d(ci, co, 3, stride=s, padding=1)
                                   for ci, co, s in zip(chans[:-1], chans[1:], cfg.cnn_strides))
        # no affine: FiLM's (1 + gamma, beta), whose bias is learned, is the affine
        self.norms = nn.ModuleList(nn.GroupNorm(min(8, co // 4), co, affine=False)
                                   for co in chans[1:])
        self.film = nn.Linear(cfg.width, 2 * sum(chans[1:]))  # all blocks' gamma, beta at once
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        self.split = [2 * co for co in chans[1:]]
        self.keypoints = SpatialSoftmax(chans[-1], cfg.keypoints)
        self.kp_token = nn.Linear(2 * cfg.keypoints, cfg.width)
        self.pool_token = nn.Linear(chans[-1], cfg.width)
        self.grid = cfg.pool_grid

    def forward(self, img: torch.Tensor, film_vec: torch.Tensor) -> torch.Tensor:
        """img uint8 (B, S, S, 3), film_vec (B, C) -> image tokens (B, Ni, C)"""
        # (B,S,S,3) -> (B,3,S,S) as a view: channels-last memory, which oneDNN convs prefer
        h = img.permute(0, 3, 1, 2).to(film_vec.dtype) * (2.0 / 255.0) - 1.0  # (B, 3, S, S)
        films = self.film(film_vec).split(self.split, dim=-1)  # per block (B, 2c)
        for conv, norm, fb in zip(self.convs, self.norms, films):
            gamma, beta = fb[:, :, None, None].chunk(2, dim=1)  # 2 x (B, c, 1, 1)
            h = F.relu(norm(conv(h)) * (1 + gamma) + beta)  # (B, c, h', w')
        kp = self.kp_token(self.keypoints(h))  # (B, C)
        pooled = F.adaptive_avg_pool2d(h, self.grid).flatten(2).transpose(1, 2)  # (B, G*G, c)
        return torch.cat([kp[:, None], self.pool_token(pooled)], dim=1)  # (B, Ni, C)


def time_embedding(tau: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of tau in [0, 1], periods 4e-3 .. 4 as in openpi. (B,) -> (B, dim)"""
    half = dim // 2
    period = 4e-3 * (4.0 / 4e-3) ** torch.linspace(0, 1, half, device=tau.device)  # (dim/2,)
    ang = tau.float()[:, None] * (2 * math.pi / period)  # (B, dim/2)
    return torch.cat([ang.sin(), ang.cos()], dim=-1).to(tau.dtype)  # (B, dim)


def token_groups(cfg: PolicyConfig, num_words: int) -> dict[str, slice]:
    """Slices of the head's keys [prefix | actions] per group, for L = num_words."""
    Ni, Nt = cfg.image_tokens, 1 + num_words
    ends = dict(third=Ni, wrist=2 * Ni, text=2 * Ni + Nt, state=2 * Ni + Nt + 1)
    ends["actions"] = ends["state"] + cfg.horizon
    return {g: slice(s, e) for (g, e), s in zip(ends.items(), [0, *list(ends.values())[:-1]])}


class DiTBlock(nn.Module):
    """DiT block with adaLN-Zero (Peebles & Xie 2023) on the flow time tau.

    Action tokens are the queries; keys/values are [prefix (cached per chunk) | action tokens].
      h = LN(x) * (1 + scale1) + shift1;  x = x + gate1 * Attn(h -> [prefix, h])
      h = LN(x) * (1 + scale2) + shift2;  x = x + gate2 * MLP(h)
    shift/scale/gate come from tau and start at 0, so each block starts as the identity.
    """

    def __init__(self, Ch: int, heads: int, mlp_ratio: int):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(Ch, elementwise_affine=False)
        self.norm2 = nn.LayerNorm(Ch, elementwise_affine=False)
        self.qkv, self.proj = nn.Linear(Ch, 3 * Ch), nn.Linear(Ch, Ch)
        self.mlp = MLP(Ch, mlp_ratio)
        self.record: list | None = None
        """set to a list to append each call's attention weights (B, nh, H, Np+H): the probe's"""

    def forward(self, x, mod, prefix_k, prefix_v, key_mask):
        """x (B, H, Ch), mod (B, 6*Ch), prefix_k/v (B, nh, Np, hd), key_mask (B, 1, 1, Np+H)
        -> x (B, H, Ch)"""
        shift1, scale1, gate1, shift2, scale2, gate2 = mod[:, None].chunk(6, dim=-1)  # (B,1,Ch)
        h = self.norm1(x) * (1 + scale1) + shift1  # (B, H, Ch)
        q, k, v = split_heads(self.qkv(h), 3, self.heads)  # 3 x (B, nh, H, hd)
        k = torch.cat([prefix_k, k], dim=2)  # (B, nh, Np+H, hd)
        v = torch.cat([prefix_v, v], dim=2)  # (B, nh, Np+H, hd)
        if self.record is None:
            a = attend(q, k, v, key_mask)  # (B, nh, H, hd)
        else:
            w = attention_weights(q, k, key_mask)  # (B, nh, H, Np+H)
            self.record.append(w)
            a = w @ v  # (B, nh, H, hd)
        x = x + gate1 * self.proj(merge_heads(a))  # (B, H, Ch)
        h = self.norm2(x) * (1 + scale2) + shift2  # (B, H, Ch)
        return x + gate2 * self.mlp(h)  # (B, H, Ch)


@dataclass
class Prefix:
    """Everything the action head needs, computed once per chunk (openpi's KV cache)."""

    tokens: torch.Tensor                        # (B, Np, C) [third | wrist | text] + state
    kv: list[tuple[torch.Tensor, torch.Tensor]]  # per DiT layer, keys and values (B, nh, Np, hd)
    head_mask: torch.Tensor                     # (B, 1, 1, Np+H) bool, the head's key mask


def sample_tau(n: int, cfg: PolicyConfig, generator: torch.Generator) -> torch.Tensor:
    """tau ~ Beta((s - tau)/s; alpha, 1) (pi0 paper), i.e. tau = s * (1 - u), u ~ Beta(alpha, 1).
    Beta(alpha, 1) has CDF u^alpha, so u = U^(1/alpha) with U uniform: exact, and seeded. (n,)"""
    U = torch.rand(n, generator=generator, device=generator.device)  # (n,)
    return cfg.tau_max * (1 - U ** (1.0 / cfg.tau_beta_alpha))  # (n,)


class VLAPolicy(nn.Module):
    """pi0.5-style policy: FiLM camera encoders + text -> trunk ("VLM") -> DiT flow head."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        C, Ch, Ni = cfg.width, cfg.head_width, cfg.image_tokens
        self.text = TextEncoder(cfg)
        self.film_reader = FiLMReader(cfg)
        self.cam_third, self.cam_wrist = FiLMCameraEncoder(cfg), FiLMCameraEncoder(cfg)
        # view embedding: which camera a token is from, plus which slot (keypoint, pool cell)
        self.view = nn.Parameter(torch.randn(3, 1, C) * 0.02)  # third, wrist, text
        self.slot = nn.Parameter(torch.randn(Ni, C) * 0.02)
        self.trunk = nn.ModuleList(Block(C, cfg.heads, cfg.mlp_ratio)
                                   for _ in range(cfg.trunk_depth))
        self.trunk_norm = nn.LayerNorm(C)
        self.state_embed = nn.Sequential(nn.Linear(cfg.state_dim, C), nn.SiLU(), nn.Linear(C, C))
        # action head
        self.prefix_kv = nn.Linear(C, cfg.head_depth * 2 * Ch)  # every layer's K, V at once
        self.action_in = nn.Linear(cfg.action_dim, Ch)
        self.action_pos = nn.Parameter(torch.randn(cfg.horizon, Ch) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(Ch, Ch), nn.SiLU(), nn.Linear(Ch, Ch))
        self.adaln = nn.Linear(Ch, cfg.head_depth * 6 * Ch + 2 * Ch)  # all layers + final
        nn.init.zeros_(self.adaln.weight)  # adaLN-Zero
        nn.init.zeros_(self.adaln.bias)
        self.head = nn.ModuleList(DiTBlock(Ch, cfg.head_heads, cfg.mlp_ratio)
                                  for _ in range(cfg.head_depth))
        self.final_norm = nn.LayerNorm(Ch, elementwise_affine=False)
        self.action_out = nn.Linear(Ch, cfg.action_dim)
        nn.init.zeros_(self.action_out.weight)  # V = 0 at init, as in DiT
        nn.init.zeros_(self.action_out.bias)

    # -- prefix: once per chunk ----------------------------------------------------------------
    def encode_prefix(self, third, wrist, state, tokens, mask_wrist=None) -> Prefix:
        """third/wrist uint8 (B,S,S,3), state (B,Q), tokens (B,L), mask_wrist bool (B,) or None
        (never masked: inference, sec. 3.3) -> Prefix"""
        B, Ni = tokens.shape[0], self.cfg.image_tokens
        if mask_wrist is None:
            mask_wrist = torch.zeros(B, dtype=torch.bool, device=tokens.device)
        state = policy_state(state, self.cfg.proprio)  # (B, Q)
        text, text_valid = self.text(tokens)  # (B, Nt, C), (B, Nt)
        film_vec = self.film_reader(text, text_valid, state)  # (B, C)
        x = torch.cat([self.cam_third(third, film_vec) + self.slot + self.view[0],  # (B,Ni,C)
                       self.cam_wrist(wrist, film_vec) + self.slot + self.view[1],  # (B,Ni,C)
                       text + self.view[2]], dim=1)  # (B, 2Ni+Nt, C)
        wrist_keep = (~mask_wrist)[:, None].expand(B, Ni)  # (B, Ni)
        key_mask = torch.cat([torch.ones_like(wrist_keep), wrist_keep, text_valid], 1)  # (B,N)
        for blk in self.trunk:
            x = blk(x, key_mask[:, None, None, :])  # (B, 2Ni+Nt, C)
        x = torch.cat([self.trunk_norm(x), self.state_embed(state)[:, None]], 1)  # (B, Np, C)
        kv = split_heads(self.prefix_kv(x), 2 * self.cfg.head_depth, self.cfg.head_heads)
        kv = list(zip(kv[0::2], kv[1::2]))  # depth x (k, v), each (B, nh, Np, hd)
        head_mask = torch.cat([key_mask, key_mask.new_ones(B, 1 + self.cfg.horizon)], 1)  # Np+H
        return Prefix(x, kv, head_mask[:, None, None, :])

    # -- action head: K times per chunk --------------------------------------------------------
    def time_conditioning(self, tau: torch.Tensor) -> torch.Tensor:
        """tau (B,) -> every DiT layer's adaLN shift/scale/gate (B, depth*6*Ch + 2*Ch).
        Depends on tau only, so the sampler computes it for all K steps in one call."""
        c = self.time_mlp(time_embedding(tau, self.cfg.head_width))  # (B, Ch)
        return self.adaln(F.silu(c))  # (B, depth*6*Ch + 2*Ch)

    def velocity(self, prefix: Prefix, x_tau: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """V_theta(phi, x_tau, q): x_tau (B, H, D), cond = time_conditioning(tau) -> (B, H, D)"""
        mods = cond.split(6 * self.cfg.head_width, dim=-1)  # depth x (B, 6Ch), then (B, 2Ch)
        x = self.action_in(x_tau) + self.action_pos  # (B, H, Ch)
        for blk, mod, (pk, pv) in zip(self.head, mods, prefix.kv):
            x = blk(x, mod, pk, pv, prefix.head_mask)  # (B, H, Ch)
        shift, scale = mods[-1][:, None].chunk(2, dim=-1)  # 2 x (B, 1, Ch)
        return self.action_out(self.final_norm(x) * (1 + scale) + shift)  # (B, H, D)

    # -- training: eq. 3 -----------------------------------------------------------------------
    def forward(self, batch: dict, generator: torch.Generator) -> torch.Tensor:
        """The flow-matching loss of eq. 3 on a model_inputs() batch with actions -> scalar."""
        prefix = self.encode_prefix(batch["third"], batch["wrist"], batch["state"],
                                    batch["tokens"], batch.get("mask_wrist"))
        return self.flow_loss(prefix, batch["actions"], generator)

    def flow_loss(self, prefix: Prefix, A: torch.Tensor,
                  generator: torch.Generator) -> torch.Tensor:
        """eq. 3 for actions A (B, H, D) -> scalar, averaged over batch, horizon and action dims
        (a constant rescale of ||.||^2)."""
        tau = sample_tau(A.shape[0], self.cfg, generator).to(A)  # (B,)
        eps = torch.randn(A.shape, generator=generator, device=generator.device).to(A)  # (B,H,D)
        t = tau[:, None, None]  # (B, 1, 1)
        x_tau = t * A + (1 - t) * eps  # (B, H, D)   tau = 0 noise, tau = 1 data
        v = self.velocity(prefix, x_tau, self.time_conditioning(tau))  # (B, H, D)
        return F.mse_loss(v, A - eps)  # target u = A - eps

    # -- inference: eq. 4 ----------------------------------------------------------------------
    @torch.inference_mode()
    def sample_actions(self, third, wrist, state, tokens, noise: torch.Tensor,
                       mask_wrist=None) -> torch.Tensor:
        """K-step Euler from noise x_0 (B, H, D) at tau = 0 to tau = 1 (eq. 4) -> (B, H, D).
        The prefix is encoded once; only the DiT head runs K times."""
        K, B = self.cfg.num_euler_steps, tokens.shape[0]
        prefix = self.encode_prefix(third, wrist, state, tokens, mask_wrist)
        x = noise.to(prefix.tokens)  # (B, H, D)
        # tau_k = k / K on an exact grid; the time conditioning of all K steps in one call
        tau = (torch.arange(K, device=x.device, dtype=x.dtype) / K).repeat_interleave(B)  # (K*B,)
        cond = self.time_conditioning(tau).view(K, B, -1)  # (K, B, depth*6*Ch + 2*Ch)
        for k in range(K):
            x = x + (1.0 / K) * self.velocity(prefix, x, cond[k])  # (B, H, D)  eq. 4
        return x


# ==============================================================================================
# Model inputs: the one path from observations to the model, for training and for Policy
# ==============================================================================================
def model_inputs(third: torch.Tensor, wrist: torch.Tensor, state: np.ndarray,
                 tokens: torch.Tensor, stats: dict, device, state_noise: float = 0.0,
                 generator: torch.Generator | None = None) -> dict:
    """uint8 images (B, S, S, 3), raw state (B, 7) numpy, token ids (B, L) -> the model's inputs.

    Training passes a generator: Gaussian noise of std state_noise is added to the normalised
    state, so the policy acts on what it sees rather than on where a demo was (README).
    """
    s = torch.from_numpy(normalise(state, stats, "state"))                 # (B, 7)
    if generator is not None:
        s = s + state_noise * torch.randn(s.shape, generator=generator,
                                          device=generator.device).cpu()
    return {"third": third.to(device), "wrist": wrist.to(device), "state": s.to(device),
            "tokens": tokens.to(device)}


def wrist_mask(place: torch.Tensor, mask_prob: float, generator: torch.Generator) -> torch.Tensor:
    """(B,) bool place-phase samples -> (B,) bool wrist hidden (sec. 3.3), each with probability
    mask_prob: inference shows the wrist, so training must show it too (README)."""
    draw = torch.rand(len(place), generator=generator, device=generator.device).cpu()  # (B,)
    return place & (draw < mask_prob)


# ==============================================================================================
# Beyond the paper: recombined and rephrased instructions, a loss on where the hand goes next
# ==============================================================================================
# Three additions of ours, each a row of Table 2 (README), built from the decomposition and the
# aligner's cuts alone; none changes the policy or inference. Two smaller ones stay where they
# are used: the policy sees the hand's height besides the finger opening (policy_state), and
# training adds Gaussian noise to the normalised state (model_inputs, TrainConfig.state_noise).
# Recombined instructions (a relabelling of full-demo samples; TrainConfig.recombine). While the
# hand carries out one sub-task of a pick-and-place demo, the other sub-task's phrase does not
# change what it should do: during "place it on the plate" the full instruction may name any
# object, during "pick up the bowl" any target. So the full instruction with that phrase swapped
# for another demo's (same suite) labels the step as correctly as its own, and the pick phrase
# stops predicting the target. Recombined strings can be instructions no demo shows whole (the
# out-of-distribution ones among them); a whole trajectory of such a pair is never shown.
#   "pick up the red cube on the shelf and place it on the plate", during the place, becomes
#   "pick up the red cube in front of the shelf and place it on the plate"
def subtask_phrase(subtask: str) -> str:
    """What a pick or place sub-task names: 'pick up the bowl' -> 'the bowl', 'place it on
    the plate' -> 'on the plate' (the grammar's two leading words dropped)."""
    return subtask.split(" ", 2)[-1]


def pick_place_phrases(demos: list[dict], alignments: list[Alignment]) -> dict[str, tuple]:
    """Full instruction -> (suite, pick phrase, place phrase), read from the decomposer's own
    sub-instructions of aligned demos of one 'pick up X' and one 'place it Y'."""
    out = {}
    for d, al in zip(demos, alignments):
        subs = [s.instruction for s in al.segments] if al.ok else []
        if len(subs) == 2 and subs[0].startswith("pick up ") and subs[1].startswith("place it "):
            instr = check_instruction(d["meta"]["instruction"])    # as build_dataset keys it
            out[instr] = (d["meta"].get("suite", ""), *map(subtask_phrase, subs))
    return out


def recombinations(demos: list[dict], alignments: list[Alignment],
                   pairs: str = "suite") -> dict[str, dict[int, dict]]:
    """Full instruction -> {sub-task k: {the instruction with the OTHER sub-task's phrase swapped
    for another phrase of that kind: its (pick, place) phrases}}. pairs = 'suite': any phrase
    of the same suite, so the pairs no demo shows (a test or held-out instruction among them)
    are said too; 'train': only a phrase that some demo pairs with the phrase kept, so every
    string said is a (pick, place) pair of the demos. Only instructions whose two phrases occur
    once each in them take part."""
    whole = {i: p for i, p in pick_place_phrases(demos, alignments).items()
             if all(i.lower().count(q) == 1 for q in p[1:])}

    def pool(suite, j, phrases):     # the phrases that may stand in for phrases[j]
        return (suite, j) if pairs == "suite" else (suite, j, phrases[1 - j])

    pools: dict[tuple, set[str]] = {}
    for suite, *phrases in whole.values():
        for j, p in enumerate(phrases):
            pools.setdefault(pool(suite, j, phrases), set()).add(p)
    out = {}
    for instr, (suite, *phrases) in whole.items():
        # during sub-task k the phrase of sub-task j = 1 - k is swapped for q
        out[instr] = {k: {instr.lower().replace(phrases[j], q): (q, phrases[1]) if j == 0
                          else (phrases[0], q)
                          for q in sorted(pools[pool(suite, j, phrases)] - {phrases[j]})}
                      for k, j in ((0, 1), (1, 0))}
    return out


def recombine(ds: DemoDataset, rows: np.ndarray, instr: torch.Tensor, prob: float,
              generator: torch.Generator) -> torch.Tensor:
    """(B,) instruction ids of a batch -> the same with each full-demo sample that has
    recombinations relabelled, with probability prob, by one of them drawn uniformly."""
    s = ds.samples[np.asarray(rows, np.int64)]                             # (B, 5)
    k = ds.segment[s[:, SAMPLE_STEP]]                                      # (B,)
    draw, which = torch.rand(2, len(rows), generator=generator, device=generator.device).tolist()
    out = instr.tolist()
    for b, (i, kb, sub) in enumerate(zip(out, k.tolist(), s[:, SAMPLE_IS_SUB].tolist())):
        alts = ds.recombined.get((i, kb))
        if alts is not None and not sub and draw[b] < prob:
            out[b] = int(alts[int(which[b] * len(alts))])
    return torch.tensor(out, dtype=instr.dtype)


# Rephrased instructions (TrainConfig.rephrase): a full-demo sample of one pick and one place is
# told, now and then, with other verbs around the same two phrases, so that the scene's own
# verbs stop being a cue and other phrasings (LIBERO's "pick up X and place it in Y" among them,
# which training never says) are read by their phrases.
#   "put the bowl on the plate" may be told "take the bowl and set it on the plate"
REPHRASINGS = ("move {x} {y}", "take {x} and set it {y}", "grab {x} and drop it {y}")


def rephrasings(ds: DemoDataset) -> dict[int, np.ndarray]:
    """Instruction id -> ids of it told in each of REPHRASINGS, for every full and recombined
    instruction of one pick and one place (ds.phrases); the new strings are appended to
    ds.instructions."""
    vocab = {s: i for i, s in enumerate(ds.instructions)}
    out = {i: np.array([vocab.setdefault(t.format(x=x, y=y), len(vocab)) for t in REPHRASINGS])
           for i, (x, y) in sorted((ds.phrases or {}).items())}
    ds.instructions.extend(list(vocab)[len(ds.instructions):])
    return out


def rephrase(instr: torch.Tensor, is_sub: torch.Tensor, alts: dict[int, np.ndarray], prob: float,
             generator: torch.Generator) -> torch.Tensor:
    """(B,) instruction ids -> the same with each full-demo sample that has rephrasings told,
    with probability prob, in one of them drawn uniformly."""
    draw, which = torch.rand(2, len(instr), generator=generator, device=generator.device).tolist()
    out = instr.tolist()
    for b, (i, sub) in enumerate(zip(out, is_sub.tolist())):
        a = alts.get(i)
        if a is not None and not sub and draw[b] < prob:
            out[b] = int(a[int(which[b] * len(a))])
    return torch.tensor(out, dtype=instr.dtype)


def subgoal_vectors(ds: DemoDataset) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) xy (m) from each step's hand to where its demo's gripper command next changes (the
    grasp during a pick, the release over the receptacle during a place), from the demo's own
    poses; (M,) bool: a change follows (none after the last release)."""
    vec, valid = np.zeros((len(ds.state), 2), np.float32), np.zeros(len(ds.state), bool)
    for a, b in ds.episodes:
        cmd = ds.actions[a:b, GRIPPER_DIM] > 0
        change = np.flatnonzero(cmd[1:] != cmd[:-1]) + 1    # first steps of a new command
        nxt = np.searchsorted(change, np.arange(b - a), side="right")    # (T,) the next change
        ok = nxt < len(change)
        goal = ds.state[a + change[np.minimum(nxt, len(change) - 1)], :2] if len(change) else 0.0
        vec[a:b] = np.where(ok[:, None], goal - ds.state[a:b, :2], 0.0)
        valid[a:b] = ok
    return vec, valid


class SubgoalLoss(nn.Module):
    """Training only: eq. 3 + weight * || W mean(third-person trunk tokens) - subgoal / 0.1 m ||^2.
    The tokens the action head reads, after they have attended to the words, must say where the
    hand goes next: for a place, the named receptacle as seen from the hand. W is not part of
    the policy, so its inputs, weights and inference stay as they are (README, "Design choices")."""

    def __init__(self, model: VLAPolicy, weight: float):
        super().__init__()
        self.model, self.weight = model, weight
        self.head = nn.Linear(model.cfg.width, 2)
        nn.init.zeros_(self.head.weight)          # draws nothing: the policy's init stays
        nn.init.zeros_(self.head.bias)

    def forward(self, batch: dict, generator: torch.Generator) -> torch.Tensor:
        m = self.model
        prefix = m.encode_prefix(batch["third"], batch["wrist"], batch["state"],
                                 batch["tokens"], batch.get("mask_wrist"))
        loss = m.flow_loss(prefix, batch["actions"], generator)
        third = prefix.tokens[:, :m.cfg.image_tokens].mean(1)              # (B, C)
        err = ((self.head(third) - 10 * batch["subgoal"]) ** 2).sum(-1)    # (B,) in dm^2
        valid = batch["subgoal_valid"].float()                             # (B,)
        return loss + self.weight * (err * valid).sum() / valid.sum().clamp(min=1)


# ==============================================================================================
# Training: demos -> decompose -> align -> D_full + D_sub -> mixed batches -> eq. 3 -> AdamW, EMA
# ==============================================================================================
# Every random draw comes from generators seeded by (seed, step) or by the seed alone, so a run
# resumed from a checkpoint continues exactly as if it had never stopped.
CKPT_FORMAT = "acvla-checkpoint-4"   # earlier formats: results/README.md
NOT_WEIGHTS = ("out", "device", "log_every", "ckpt_every", "exec_steps")  # change no weight


def recipe(train_config: TrainConfig | dict) -> dict:
    """The settings that make the weights: what --resume and the ablation's reuse compare."""
    d = asdict(train_config) if isinstance(train_config, TrainConfig) else dict(train_config)
    d["demos"] = os.path.abspath(d["demos"])   # data/demos and /repo/data/demos are one folder
    return {k: v for k, v in d.items() if k not in NOT_WEIGHTS}


def set_seed(seed: int) -> None:
    """Seed the global generators once (model init); every sampler gets its own generator."""
    np.random.seed(seed)
    torch.manual_seed(seed)


def pick_device(name: str = "auto") -> torch.device:
    """'auto' = cuda -> mps -> cpu; otherwise the device named, if this torch can use it."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "mps" if (
            torch.backends.mps.is_available()) else "cpu"
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device {name}: not a device name (cpu, cuda, cuda:1, mps)") from None
    check(device.type != "cuda" or torch.cuda.is_available(), f"--device {name}",
          "this torch build sees no CUDA GPU; use --device cpu")
    check(device.type != "mps" or torch.backends.mps.is_available(), f"--device {name}",
          "MPS is not available here; use --device cpu")
    return device


def update_ema(ema: list[torch.Tensor], params: list[torch.Tensor], decay: float) -> None:
    """ema <- ema + (1 - decay) * (p - ema), for all tensors in one call."""
    torch._foreach_lerp_(ema, params, 1 - decay)


def optimise(net: nn.Module, opt, params: list, ema: list | None, batch: dict,
             generator: torch.Generator, grad_clip: float, ema_decay: float) -> torch.Tensor:
    """One training step: the loss of eq. 3, backward, gradient clipping, AdamW, EMA -> loss."""
    loss = net(batch, generator)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, grad_clip, foreach=True)
    opt.step()
    if ema is not None:
        with torch.no_grad():
            update_ema(ema, params, ema_decay)
    return loss


def lr_at(step: int, lr: float, warmup: int, steps: int) -> float:
    """Linear warm-up to lr, then cosine decay to lr / 10 at `steps`."""
    if step < warmup:
        return lr * (step + 1) / warmup
    progress = (step - warmup) / max(1, steps - warmup)
    return lr * (0.1 + 0.45 * (1 + math.cos(math.pi * min(1.0, progress))))


def ensure_demos(cfg: TrainConfig, log=print) -> Path:
    """The demo folder, generated with the simulator's expert (seed 0, whatever cfg.seed: every
    training seed shares one set, `sim_tasks.py demos`'s) when it has no index.json."""
    folder = Path(cfg.demos)
    if not (folder / "index.json").exists():
        log(f"generating {cfg.demos_per_task} expert demos per task into {folder} ...")
        sim_tasks.generate_demos(folder, sim_tasks.TRAIN_SUITES, cfg.demos_per_task,
                                 cfg.image_size, seed=0, log=log)
    return folder


def prepare_dataset(cfg: TrainConfig, decomposer: Decomposer, log=print) -> DemoDataset:
    """Demos (generated by the simulator's expert once, cached on disk) -> sub-tasks -> dataset."""
    folder = ensure_demos(cfg, log)
    demos = sim_tasks.load_demo_dir(folder)
    check(bool(demos), f"{folder}", "lists no demos; delete its index.json to regenerate it")
    check(demos[0]["third"].shape[1] == cfg.image_size, f"{folder}", f"holds "
          f"{demos[0]['third'].shape[1]} px demos, --image-size is {cfg.image_size}; use another "
          f"--demos folder")
    tasks = {(t.id, t.instruction) for t in sim_tasks.all_tasks(sim_tasks.TRAIN_SUITES)}
    found = {(d["meta"].get("task"), d["meta"].get("instruction")) for d in demos}
    check(found == tasks, f"{folder}", f"holds demos of {len(found)} tasks, {len(found - tasks)} "
          f"of them not among the {len(tasks)} the benchmark trains on (an older task table?); "
          f"use another --demos folder")
    per_task = collections.Counter(d["meta"].get("task") for d in demos)
    check(set(per_task.values()) == {cfg.demos_per_task}, f"{folder}", f"holds "
          f"{sorted(set(per_task.values()))} demos per task, --demos-per-task is "
          f"{cfg.demos_per_task}; use another --demos folder")
    made = tuple(demos[0]["meta"].get(k, 0.0) for k in ("action_noise", "arrival_kick"))
    if made != (sim_tasks.DEMO_ACTION_NOISE, sim_tasks.DEMO_ARRIVAL_KICK):
        warnings.warn(f"{folder}: demos made with (action noise, arrival kick) {made} m, not the "
                      f"benchmark's; expect other numbers than README's")
    subtasks = decompose_demos(demos, decomposer)
    alignments, fit = align_demos(demos, subtasks, cfg.align)
    recombine = cfg.recombine_pairs if cfg.recombine else None
    ds = build_dataset(demos, alignments, cfg.horizon, cfg.align, recombine=recombine)
    log(f"{len(demos)} demos, {len(ds.actions)} steps; {fit}")
    log(f"aligned {len(demos) - len(ds.left_out) - len(ds.dropped)} demos, left out "
        f"{len(ds.left_out)} (full-demo samples only), dropped {len(ds.dropped)}; "
        f"{len(ds.full_ids)} full-demo and {len(ds.sub_ids)} sub-task samples")
    return ds


def load_checkpoint(path: str | Path) -> dict:
    """torch.load with weights_only=True, and a one-line error for a wrong or damaged file."""
    path = Path(path)
    check(path.is_file(), f"no checkpoint at {path}", "train one with `python acvla.py train`")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle, zip and torch raise many types for a damaged file
        raise ValueError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e}); it may "
                         f"be truncated: retrain, or resume from an older copy") from None
    found = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
    check(found == CKPT_FORMAT, f"{path}", f"format {found!r}, not {CKPT_FORMAT}: another version "
          f"of acvla.py wrote it; retrain, or check out that version")
    return ck


def set_aside(out: Path, log) -> None:
    """A fresh run never overwrites a finished one: earlier files move to out/old-<time>/."""
    old = [p for p in sorted(out.glob("*")) if p.is_file() and p.suffix in (".pt", ".json",
                                                                           ".jsonl")]
    if old:
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(old[0].stat().st_mtime))
        (out / f"old-{stamp}").mkdir(exist_ok=True)
        for p in old:
            os.replace(p, out / f"old-{stamp}" / p.name)
        log(f"{out} held an earlier run: moved to {out / f'old-{stamp}'} (--resume continues one)")


def train(cfg: TrainConfig, decomposer: Decomposer | None = None, resume: bool = False,
          stop_at: int | None = None, log=print) -> Path:
    """Train one policy; returns the checkpoint path. Works alone or under torchrun (DDP).
    resume: continue from cfg.out/checkpoint.pt, same recipe required. stop_at: checkpoint and
    return at this step, as an interrupted run would. Ctrl-C checkpoints, then re-raises."""
    # -- DDP: under torchrun one process per device, gradients all-reduced ---------------------
    world, rank = int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))
    device = pick_device(cfg.device)
    if world > 1:
        import torch.distributed as dist
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        check(cfg.batch_size % world == 0, f"--batch-size {cfg.batch_size}",
              f"must divide by the {world} processes")
    say = log if rank == 0 else (lambda *a, **k: None)
    out = Path(cfg.out)
    ckpt_path = out / "checkpoint.pt"
    if world > 1 and rank != 0:
        torch.distributed.barrier()            # rank 0 generates the demos first
    ds = prepare_dataset(cfg, decomposer or RuleDecomposer(), log=say)
    if world > 1 and rank == 0:
        torch.distributed.barrier()
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        if not resume:
            set_aside(out, say)

    rephrased = rephrasings(ds) if cfg.rephrase else {}       # before the vocabulary is built
    tokenizer = Tokenizer.build(ds.instructions)
    instr_tokens = tokenizer.encode(ds.instructions)                       # (n_instr, L)
    pcfg = cfg.policy_config(len(tokenizer), max(24, instr_tokens.shape[1]))
    set_seed(cfg.seed)
    model = VLAPolicy(pcfg).to(device)
    params = list(model.parameters())
    ema = [p.detach().clone() for p in params] if cfg.ema else None
    aux = SubgoalLoss(model, cfg.subgoal).to(device) if cfg.subgoal else None
    subgoal, subgoal_valid = subgoal_vectors(ds) if aux else (None, None)  # (M, 2), (M,)
    opt = torch.optim.AdamW(params + (list(aux.head.parameters()) if aux else []), lr=cfg.lr,
                            weight_decay=cfg.weight_decay, fused=True)
    # -- resume: weights, optimiser, EMA and step; the batches and noise follow from the step --
    start = 0
    if resume and ckpt_path.exists():
        ck = load_checkpoint(ckpt_path)
        changed = [k for k, v in recipe(cfg).items() if recipe(ck["train_config"]).get(k) != v]
        check(not changed, f"--resume {ckpt_path}", f"trained with other settings "
              f"({', '.join(changed)}); resume with the same flags")
        check(ck["vocab"] == tokenizer.vocab and ck["norm"] == ds.stats, f"--resume {ckpt_path}",
              f"the demos in {cfg.demos} are not the ones it was trained on")
        model.load_state_dict(ck["model"])
        if aux:
            aux.head.load_state_dict(ck["subgoal_head"])
        opt.load_state_dict(ck["optimizer"])
        for e, v in zip(ema or [], ck["ema"]):
            e.copy_(v)
        start = ck["step"]
        say(f"resumed {ckpt_path} at step {start}")
    net = aux or model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel
        net = DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda"
                                      else None)
    per_rank = cfg.batch_size // world
    sampler = MixedSampler(ds.full_ids, ds.sub_ids, per_rank, cfg.sub_ratio,
                           np.random.default_rng([cfg.seed, rank]))
    for _ in range(start):                     # replay the index stream: exact resume, ~us/step
        sampler.next_batch()

    def checkpoint(step):
        if rank == 0:
            payload = dict(format=CKPT_FORMAT, step=step, model=model.state_dict(),
                           ema=[e.cpu() for e in ema or []], optimizer=opt.state_dict(),
                           subgoal_head=aux.head.state_dict() if aux else None,
                           train_config=asdict(cfg), policy_config=asdict(pcfg),
                           vocab=tokenizer.vocab, norm=ds.stats, exec_steps=cfg.exec_steps,
                           control_hz=round(1 / sim_tasks.CONTROL_DT), made_by=made_by)
            write_atomic(ckpt_path, lambda tmp: torch.save(payload, tmp))

    say(f"training {sum(p.numel() for p in model.parameters()) / 1e6:.2f}M parameters on "
        f"{device}{f' x {world}' if world > 1 else ''}: {cfg.steps} steps, batch {cfg.batch_size}, "
        f"sub-task ratio {cfg.sub_ratio}, wrist mask "
        f"{f'on (p = {cfg.mask_prob})' if cfg.mask_prob else 'off'}"
        f"{f', subgoal loss x {cfg.subgoal} (in the loss printed)' if aux else ''}")
    noise = torch.Generator(device=device)
    made_by = provenance()                    # of the process that writes the checkpoints
    t_log, losses = time.time(), []           # rate and ETA over the last log interval
    logf = open(out / "train_log.jsonl", "a") if rank == 0 else None
    model.train()
    done, stop = start, []
    handlers = {}                             # Ctrl-C or a kill ends the step first
    if threading.current_thread() is threading.main_thread():
        handlers = {s: signal.signal(s, lambda *_: stop.append(True))
                    for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for step in range(start, min(cfg.steps, stop_at or cfg.steps)):
            noise.manual_seed(cfg.seed * 1_000_003 + step * 7919 + rank)  # state, mask, tau, eps
            rows = sampler.next_batch()
            b = collate(ds, rows)
            instr = recombine(ds, rows, b["instr"], cfg.recombine, noise) if cfg.recombine \
                else b["instr"]
            if cfg.rephrase:
                instr = rephrase(instr, b["is_sub"], rephrased, cfg.rephrase, noise)
            batch = model_inputs(b["third"], b["wrist"], b["state"], instr_tokens[instr],
                                 ds.stats, device, cfg.state_noise, noise)
            batch["mask_wrist"] = wrist_mask(b["mask_wrist"], cfg.mask_prob, noise).to(device)
            batch["actions"] = b["actions"].to(device)                     # (B, H, 7)
            if aux:
                at = ds.samples[rows, SAMPLE_STEP]
                batch["subgoal"] = torch.from_numpy(subgoal[at]).to(device)          # (B, 2) m
                batch["subgoal_valid"] = torch.from_numpy(subgoal_valid[at]).to(device)  # (B,)
            lr = lr_at(step, cfg.lr, cfg.warmup, cfg.steps)
            for group in opt.param_groups:
                group["lr"] = lr
            loss = optimise(net, opt, params, ema, batch, noise, cfg.grad_clip, cfg.ema)
            losses.append(loss.item())
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                rate = len(losses) / (time.time() - t_log)
                eta = (cfg.steps - done) / rate
                say(f"step {done:6d}/{cfg.steps}  loss {np.mean(losses):.4f}  {rate:.1f} steps/s "
                    f"({rate * cfg.batch_size:.0f} samples/s)  "
                    f"ETA {eta // 60:.0f}m{eta % 60:02.0f}s")
                if logf:
                    logf.write(json.dumps({"step": done, "loss": float(np.mean(losses)),
                                           "lr": lr, "steps_per_s": rate}) + "\n")
                    logf.flush()
                t_log, losses = time.time(), []
            if done % cfg.ckpt_every == 0 or done in (cfg.steps, stop_at) or stop:
                checkpoint(done)
            if stop:
                say(f"interrupted at step {done}: {ckpt_path} saved; run the same command with "
                    f"--resume to continue exactly")
                raise KeyboardInterrupt
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        if logf:
            logf.close()
        if world > 1:
            torch.distributed.destroy_process_group()
    return ckpt_path


# ==============================================================================================
# Policy: a checkpoint driving a robot or the simulator (sim_tasks' BatchPolicy protocol)
# ==============================================================================================
class Policy:
    """Observation dicts + instructions -> one action per step, for one or many episodes.

    Chunks of H actions are sampled with K Euler steps (eq. 4) and the first exec_steps are
    executed before re-planning. The wrist view is never masked at inference (sec. 3.3).
    Each episode draws its flow noise from its own generator, seeded by (seed, episode seed), so
    its actions do not depend on which episodes share its batch.
    """

    def __init__(self, ck: dict, device="cpu", use_ema: bool = True, exec_steps: int | None = None,
                 seed: int = 0):
        self.cfg = PolicyConfig(**ck["policy_config"])
        self.exec_steps = ck["exec_steps"] if exec_steps is None else exec_steps
        check(1 <= self.exec_steps <= self.cfg.horizon, f"--exec-steps {self.exec_steps}",
              f"between 1 and the horizon {self.cfg.horizon}")
        self.device = torch.device(device)
        self.model = VLAPolicy(self.cfg)
        self.model.load_state_dict(ck["model"])
        if use_ema and ck["ema"]:
            with torch.no_grad():
                for p, e in zip(self.model.parameters(), ck["ema"]):
                    p.copy_(e)
        self.model.to(self.device).eval()
        self.tokenizer = Tokenizer(ck["vocab"])
        self.stats = ck["norm"]
        self.image_size, self.control_hz = self.cfg.image_size, ck["control_hz"]
        self.seed = seed
        self.trained = {k: ck.get(k) for k in ("step", "train_config", "made_by")}
        self.queues: list[list[np.ndarray]] = []     # per episode: actions still to execute
        self.noise: list[torch.Generator] = []        # per episode: its flow-noise generator

    def reset(self, episode_seeds=(0,)) -> None:
        """Start one episode per seed: empty queues, fresh noise."""
        self.queues = [[] for _ in episode_seeds]
        self.noise = [torch.Generator().manual_seed(int(np.random.SeedSequence(
            [self.seed, s]).generate_state(1)[0])) for s in episode_seeds]

    def predict_chunks(self, obs: list[dict], instructions: list[str],
                       noise: torch.Tensor) -> np.ndarray:
        """obs (B dicts, sim_tasks.observation_spec), noise x_0 (B, H, 7) -> (B, H, 7) actions in
        robot units (delta m, delta rad, gripper -1/+1)."""
        third, wrist = (torch.from_numpy(np.stack([o[k] for o in obs])) for k in ("third", "wrist"))
        state = np.stack([np.r_[o["ee_pose"], o["gripper"]] for o in obs])  # (B, 7) raw
        check(third.shape[1:] == (self.image_size, self.image_size, 3) and third.dtype ==
              torch.uint8 and wrist.shape == third.shape, f"camera images {tuple(third.shape)}",
              f"this policy reads uint8 ({self.image_size}, {self.image_size}, 3) from both "
              "cameras")
        tokens = self.tokenizer.encode(instructions)                        # (B, L)
        check(tokens.shape[1] <= self.cfg.max_text_len, f"an instruction of {tokens.shape[1]} "
              f"words", f"this policy reads at most {self.cfg.max_text_len}")
        x = model_inputs(third, wrist, state, tokens, self.stats, self.device)
        a = self.model.sample_actions(x["third"], x["wrist"], x["state"], x["tokens"],
                                      noise)                                # (B, H, 7)
        a = unnormalise(a.float().cpu().numpy(), self.stats, "action")
        a[..., GRIPPER_DIM] = np.where(a[..., GRIPPER_DIM] > 0, 1.0, -1.0)
        return a

    def act_batch(self, obs: list[dict], instructions: list[str],
                  episodes: list[int] | None = None) -> np.ndarray:
        """One action (B, 7) for each of the episodes (indices into reset's seeds; default
        0..B-1); those whose queue ran out re-plan together in one forward pass."""
        episodes = list(range(len(obs))) if episodes is None else list(episodes)
        if not self.queues:
            self.reset(episodes)
        empty = [j for j, e in enumerate(episodes) if not self.queues[e]]
        if empty:
            shape = (self.cfg.horizon, self.cfg.action_dim)
            noise = torch.stack([torch.randn(shape, generator=self.noise[episodes[j]])
                                 for j in empty])                           # (B', H, 7)
            chunks = self.predict_chunks([obs[j] for j in empty],
                                         [instructions[j] for j in empty], noise)
            for j, c in zip(empty, chunks):
                self.queues[episodes[j]] = list(c[:self.exec_steps])
        return np.stack([self.queues[e].pop(0) for e in episodes])

    def needs_images(self, episode: int) -> bool:
        """True when the episode's next action starts a new chunk, the only time images are read."""
        return not self.queues[episode]

    def act(self, obs: dict, instruction: str) -> np.ndarray:
        """One observation dict -> one action (7,): the call a robot loop makes (piper.py)."""
        return self.act_batch([obs], [instruction])[0]


def load_policy(path: str | Path, device: str = "cpu", **kw) -> Policy:
    """A checkpoint -> Policy (evaluation, and piper.py on a real arm)."""
    return Policy(load_checkpoint(path), device=device, **kw)


# ==============================================================================================
# CLI
# ==============================================================================================
def make_decomposer(args) -> Decomposer:
    """Rules by default; the LLM when --llm-url or ACVLA_LLM_URL is set (flags win over the
    environment: ACVLA_LLM_URL, ACVLA_LLM_MODEL, ACVLA_LLM_API_KEY); cached with --cache."""
    env = os.environ
    url = args.llm_url or env.get("ACVLA_LLM_URL", "")
    dec: Decomposer = RuleDecomposer()
    if url or args.llm_model:
        dec = LLMDecomposer(LLMConfig(url, args.llm_model or env.get("ACVLA_LLM_MODEL", ""),
                                      args.llm_key or env.get("ACVLA_LLM_API_KEY", ""),
                                      args.llm_timeout))
    return CachedDecomposer(dec, args.cache) if args.cache else dec


def timeline(al: Alignment, eps: float, truth: np.ndarray | None = None, width: int = 120) -> str:
    """ASCII picture of one demo: gripper, motion, cuts, per-step phase, ground truth if given."""
    T = len(al.closed)
    if T == 0:
        return "  (no steps to draw)"
    w = max(1, math.ceil(T / width))                   # steps per character
    cols = list(range(0, T, w))
    ruler = [" "] * len(cols)
    for j in range(0, len(cols), 10):                  # a step number every 10 characters
        ruler[j:j + len(str(cols[j]))] = str(cols[j])
    used = {s.start for s in al.segments[1:]}
    found = {c.step for c in al.cuts}

    def mark(t):
        span = range(t, t + w)
        if any(u in span for u in used):
            return "|"
        return ":" if any(c in span for c in found) else " "

    lines = {
        "step": "".join(ruler[:len(cols)]),
        "gripper": "".join("#" if al.closed[t:t + w].mean() > 0.5 else "." for t in cols),
        "motion": "".join("." if al.speed[t:t + w].max() < eps else
                          "-" if al.speed[t:t + w].max() < 5 * eps else "=" for t in cols),
        "cuts": "".join(mark(t) for t in cols),
    }
    if al.phase is not None:
        lines["phase"] = "".join("pPro"[al.phase[t]] for t in cols)
    if truth is not None and len(truth) == T:
        lines["truth"] = "".join(str(int(truth[t]) % 10) for t in cols)
    legend = (f"  ({w} step(s) per char; gripper # closed; motion . < eps, - < 5 eps, = faster; "
              f"cuts | used, : found but unused;\n   phase p pick, P place (wrist masked), "
              f"r release, o other; truth = ground-truth sub-task index)")
    return "\n".join(f"  {k:<8}{v}" for k, v in lines.items()) + "\n" + legend


def print_alignment_report(demos: list[dict], subtasks: list, alignments: list[Alignment],
                           fit: EpsFit, show: int | None = None) -> None:
    """What `align` prints: eps, demos aligned and left out (why), segment lengths, a timeline
    (with the simulator's sub-task labels where the demos carry them)."""
    print(fit)
    if fit.source != "given" and fit.separation < 0.5:
        print("  warning: log D is not clearly bimodal; check the timeline below or pass --eps")
    ok = [i for i, a in enumerate(alignments) if a.ok]
    print(f"aligned {len(ok)} / {len(demos)} demos; left out {len(demos) - len(ok)}")
    reasons: dict[str, list[int]] = {}
    for i, a in enumerate(alignments):
        if not a.ok:
            reasons.setdefault(a.reason, []).append(i)
    for r, ids in sorted(reasons.items(), key=lambda kv: -len(kv[1])):
        print(f"  {len(ids):4d} x {r}  (demos {', '.join(map(str, ids[:8]))}"
              f"{', ...' if len(ids) > 8 else ''})")
    by_phase: dict[str, list[int]] = {}
    for i in ok:
        for s in alignments[i].segments:
            by_phase.setdefault(s.phase, []).append(s.end - s.start)
    for ph, lens in by_phase.items():
        print(f"  {ph:<6} segments: {len(lens):5d}, mean {np.mean(lens):.1f} steps")
    labelled = [i for i, d in enumerate(demos) if "subtasks" in d.get("meta", {})]
    if labelled:
        agree = sum(subtasks[i] == demos[i]["meta"]["subtasks"] for i in labelled)
        print(f"decomposer matches meta['subtasks'] on {agree} / {len(labelled)} demos")
    show = min(max(show if show is not None else (ok[0] if ok else 0), 0), len(demos) - 1)
    al, truths = alignments[show], [np.asarray(d.get("subtask", [-1])) for d in demos]
    has_truth = [i for i, t in enumerate(truths) if len(t) and t.min() >= 0]
    print(f"\ndemo {show}: {demos[show]['meta'].get('instruction')!r}, T = "
          f"{len(demos[show]['actions'])}" + (f"  LEFT OUT: {al.reason}" if not al.ok else ""))
    for s in al.segments:
        print(f"  [{s.start:4d}, {s.end:4d})  {s.phase:<6} {s.instruction}")
    print(timeline(al, fit.eps, truths[show] if show in has_truth else None))


def field_docs(cls) -> dict[str, str]:
    """The docstring under each dataclass field: the one place a flag is documented. The class is
    cut out of its file here because inspect.getsource parses the whole file once per class."""
    source = Path(inspect.getsourcefile(cls)).read_text()
    body = re.search(rf"^class {cls.__name__}\b.*?(?=^\S|\Z)", source, re.M | re.S).group()
    return dict(re.findall(r"^    (\w+): [^\n]*\n    \"\"\"(.+?)\"\"\"", body, re.M))


def add_config_flags(p: argparse.ArgumentParser, cls, tiny: dict | None = None) -> None:
    """One flag per field of a config dataclass, its docstring the help; defaults None, so
    config_from_args can tell a given flag from an absent one."""
    docs = field_docs(cls)
    for f in fields(cls):
        if f.name in ("tiny", "align"):
            continue
        default = f.default
        also = f"; --tiny: {tiny[f.name]}" if tiny and f.name in tiny else ""
        kw = dict(help=f"{docs[f.name]} (default {default}{also})", default=None)
        if isinstance(default, bool):
            kw["action"] = argparse.BooleanOptionalAction
        else:
            kw["type"] = float if default is None else type(default)
        p.add_argument("--" + f.name.replace("_", "-"), **kw)


def config_from_args(cls, args, **base):
    """The flags given on the command line (over `base`) -> a config of class cls."""
    given = {f.name: getattr(args, f.name) for f in fields(cls)
             if getattr(args, f.name, None) is not None}
    return cls(**{**base, **given})


def parse_ints(text: str, flag: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"{flag} {text!r}: give a comma list of integers, e.g. 0,1,2") from None


def print_results(name: str, res: dict, path: Path) -> None:
    if path.exists():
        print(f"replacing the earlier {path}")
    write_atomic(path, json.dumps(res, indent=1))
    print(sim_tasks.format_table({name: res}))
    means = "".join(f", {k} {100 * res[k]:.1f}" for k in ("in_d", "val", "ood")
                    if res.get(k) is not None)
    print(f"(success %, {res['episodes_per_seed']} episodes per task x {len(res['seeds'])} "
          f"seed(s){means}; written to {path})")
    print("grasped the named object (%, README): " + ", ".join(
        f"{k} {100 * v['grasped']:.0f}" for k, v in res["suites"].items()))


def evaluate_policy(policy: Policy, suites, episodes: int, seeds, log=print,
                    paraphrased: bool = False, **extra) -> dict:
    """sim_tasks.evaluate, with how the policy was trained and run recorded next to its figures:
    the checkpoint's step, training config and provenance ('trained'), this run's ('made_by')."""
    res = sim_tasks.evaluate(policy, suites, episodes, seeds, paraphrased, log=log)
    return {**res, "exec_steps": policy.exec_steps,
            "trained": policy.trained, "made_by": provenance(), **extra}


def cmd_decompose(args) -> int:
    dec = make_decomposer(args)
    if args.demos:
        demos = sim_tasks.load_demo_dir(args.demos)
        out = {str(d["meta"].get("instruction")): subs
               for d, subs in zip(demos, decompose_demos(demos, dec))}
        print(json.dumps(out, indent=1))
        return 0
    check(args.instruction is not None, "decompose", "give an instruction or --demos DIR")
    print(json.dumps(dec.decompose(args.instruction)))
    return 0


def load_lerobot(folder: str | Path, state_key: str = "observation.state", xyz=(0, 1, 2),
                 gripper: str = "action:6") -> list[dict]:
    """A local LeRobot v3 dataset -> demo dicts for decompose_demos / align_demos, without images
    (the aligner reads poses, the gripper and the instruction). Reads meta/info.json,
    meta/tasks.parquet (task strings and their task_index) and data/*/*.parquet (a row per frame:
    episode_index, frame_index, task_index, timestamp, state, action). ee_pose = state[:, xyz]
    with zero rpy; the `gripper` column (action:N or state:N) becomes both actions[:, 6] (for
    --gripper command: > 0 closed, LIBERO's sign) and the opening (--gripper opening)."""
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise ValueError("reading a LeRobot dataset needs pyarrow: pip install pyarrow") from None
    root, where = Path(folder), f"--lerobot {folder}"
    check((root / "meta" / "info.json").is_file(), where, "no meta/info.json: not a LeRobot folder")
    info = json.loads((root / "meta" / "info.json").read_text())
    version = str(info.get("codebase_version"))
    check(version.startswith("v3"), where, f"codebase_version {version}; this reads v3.x")
    source, _, dim = gripper.partition(":")
    key = {"action": "action", "state": state_key}.get(source)
    check(key is not None and dim.isdigit(), f"--lerobot-gripper {gripper}", "e.g. action:6")
    missing = [k for k in (state_key, "action") if k not in info.get("features", {})]
    check(not missing, where, f"meta/info.json has no feature {', '.join(missing)}; name yours "
          f"with --lerobot-state")
    files = sorted((root / "data").glob("*/*.parquet"))
    check(bool(files), where, "no data/*/*.parquet files")
    rows = [r for f in files for r in pq.read_table(f, columns=["episode_index", "frame_index",
            "task_index", "timestamp", state_key, "action"]).to_pylist()]
    tasks = {r["task_index"]: next(v for v in r.values() if isinstance(v, str))
             for r in pq.read_table(root / "meta" / "tasks.parquet").to_pylist()}
    episodes: dict[int, list[dict]] = {}
    for r in rows:                                                      # one pass over the frames
        episodes.setdefault(r["episode_index"], []).append(r)
    demos = []
    for e in sorted(episodes):
        ep = sorted(episodes[e], key=lambda r: r["frame_index"])
        state = np.asarray([r[state_key] for r in ep], np.float64)           # (T, state dim)
        g = np.asarray([r[key][int(dim)] for r in ep], np.float64)            # (T,)
        actions = np.zeros((len(ep), 7))
        actions[:, 6] = g
        demos.append({"ee_pose": np.c_[state[:, list(xyz)], np.zeros((len(ep), 3))],
                      "gripper": g, "actions": actions,                    # timestamp: (T,) s
                      "timestamp": np.asarray([r["timestamp"] for r in ep], np.float32),
                      "meta": {"instruction": tasks[ep[0]["task_index"]], "episode_index": e}})
    return demos


def lerobot_subtask_rows(segments: list[Segment], timestamps: np.ndarray) -> list[dict]:
    """An episode's segments -> its LeRobot `language_persistent` rows, each stamped with its
    first frame's time, so LeRobot's active_at(t, style='subtask') gives the segment holding t."""
    return [{"role": "assistant", "content": s.instruction, "style": "subtask",
             "timestamp": float(timestamps[s.start]), "camera": None, "tool_calls": None}
            for s in segments]


def with_subtask_column(table, rows: dict[int, list[dict]]):
    """A data file's table -> the same with `language_persistent` (last): each frame holds its
    episode's whole list, sorted as LeRobot's writer sorts; rows of other styles already there
    are kept, 'subtask' rows replaced by rows[episode] (none where it has none)."""
    import pyarrow as pa
    name = "language_persistent"
    had = name in table.column_names
    row = pa.struct([pa.field("role", pa.string(), False), ("content", pa.string()),
                     ("style", pa.string()), pa.field("timestamp", pa.float32(), False),
                     ("camera", pa.string()), ("tool_calls", pa.list_(pa.string()))])
    episodes, first, of_frame = np.unique(table["episode_index"].to_numpy(), return_index=True,
                                          return_inverse=True)           # (E,), (E,), (N,)
    old = table[name].take(first).to_pylist() if had else [None] * len(episodes)
    lists = [sorted([r for r in o or [] if r["style"] != "subtask"] + rows.get(int(e), []),
                    key=lambda r: (r["timestamp"], r["style"] or "", r["role"] or ""))
             for e, o in zip(episodes, old)]
    column = pa.array(lists, table.schema.field(name).type if had else pa.list_(row))
    return table.drop_columns([name] if had else []).append_column(name, column.take(of_frame))


def write_lerobot_subtasks(folder: str | Path, out: str | Path, rows: dict[int, list[dict]]):
    """Copy a LeRobot v3 folder to a new folder out: data files with_subtask_column(rows) (same
    rows, order, row groups), info.json declaring it, videos/ and images/ hard-linked (copied
    across disks), the rest copied; built in .out.partial, then renamed: out is whole or absent."""
    import shutil
    import pyarrow.parquet as pq
    src, out = Path(folder), Path(out)
    check(src.resolve() not in out.resolve().parents, f"--write {out}", "is inside --lerobot")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)                # what a killed run left behind
    data = set(src.glob("data/*/*.parquet"))
    link = os.stat(src).st_dev == os.stat(out.parent).st_dev   # hard links need one disk

    def link_or_copy(a: str, b: str) -> None:             # media are big and never rewritten
        media = link and Path(a).relative_to(src).parts[0] in ("videos", "images")
        (os.link if media else shutil.copy2)(a, b)
    try:
        shutil.copytree(src, tmp, copy_function=link_or_copy,
                        ignore=lambda d, names: [n for n in names if Path(d, n) in data])
        for f in sorted(data):
            pf = pq.ParquetFile(f)
            table = with_subtask_column(pf.read(), rows)
            sizes = [pf.metadata.row_group(g).num_rows for g in range(pf.num_row_groups)]
            with pq.ParquetWriter(tmp / f.relative_to(src), table.schema) as writer:
                for start, n in zip(np.cumsum([0] + sizes[:-1]), sizes):
                    writer.write_table(table.slice(start, n))
        info = json.loads((src / "meta" / "info.json").read_text())
        info["features"]["language_persistent"] = {"dtype": "language", "shape": [1], "names": None}
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
        os.rename(tmp, out)
    except BaseException:                                 # Ctrl-C, a full disk, a bad file
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def cmd_align(args) -> int:
    t0 = time.time()
    cfg = config_from_args(AlignConfig, args)
    source = args.lerobot or args.demos
    check(bool(source), "align", "give --demos DIR or --lerobot DIR")
    check(not args.write or bool(args.lerobot), f"--write {args.write}", "needs --lerobot DIR")
    check(not args.write or not Path(args.write).exists(), f"--write {args.write}",
          "already exists; remove it or name a new folder")
    demos = (load_lerobot(args.lerobot, args.lerobot_state, parse_ints(args.lerobot_xyz,
             "--lerobot-xyz"), args.lerobot_gripper) if args.lerobot else
             sim_tasks.load_demo_dir(args.demos))
    check(bool(demos), f"{source}", "holds no demos")
    subtasks = decompose_demos(demos, make_decomposer(args))
    alignments, fit = align_demos(demos, subtasks, cfg)
    print(f"{len(demos)} demos from {source}; H = {cfg.disp_horizon}, gripper = "
          f"{cfg.gripper}, debounce {cfg.min_run} steps")
    print_alignment_report(demos, subtasks, alignments, fit, args.show)
    if not args.write:
        return 0
    for d, al in zip(demos, alignments):
        print(f"episode {d['meta']['episode_index']}: " + (f"{len(al.segments)} sub-tasks from "
              f"frames {', '.join(str(s.start) for s in al.segments)}" if al.ok else
              f"left empty ({al.reason})"))
    write_lerobot_subtasks(args.lerobot, args.write, {d["meta"]["episode_index"]:
                           lerobot_subtask_rows(al.segments, d["timestamp"])
                           for d, al in zip(demos, alignments)})
    n_ok = sum(al.ok for al in alignments)
    print(f"wrote {args.write}: {n_ok} episodes labelled, {len(demos) - n_ok} left empty, "
          f"{sum(len(d['actions']) for d in demos)} frames, {time.time() - t0:.1f} s")
    return 0


def cmd_train(args) -> int:
    cfg = config_from_args(TrainConfig, args, **(TINY if args.tiny else {}),
                           align=config_from_args(AlignConfig, args))
    check(args.eval_episodes is None or args.eval_episodes >= 0,
          f"--eval-episodes {args.eval_episodes}", "must be >= 0")
    t0 = time.time()
    ckpt = train(cfg, make_decomposer(args), resume=args.resume)
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    log = [json.loads(line) for line in (ckpt.parent / "train_log.jsonl").read_text().splitlines()]
    picks = [log[i] for i in sorted({round(i * (len(log) - 1) / 4) for i in range(5)})]  # <= 5
    print("loss by step: " + ", ".join(f"{r['step']}: {r['loss']:.3f}" for r in picks))
    if args.eval_episodes == 0:
        return 0
    episodes = args.eval_episodes or (2 if cfg.tiny else 10)
    print(f"evaluating {ckpt} ({episodes} episodes per task) ...")
    suites = sim_tasks.TRAIN_SUITES + sim_tasks.VAL_SUITES     # the test suites: `eval`, once
    res = evaluate_policy(load_policy(ckpt, pick_device(cfg.device)), suites, episodes,
                          (0,), ckpt=str(ckpt))
    print_results(Path(cfg.out).name, res, Path(cfg.out) / "eval.json")
    print(f"total {time.time() - t0:.0f}s")
    return 0


def cmd_eval(args) -> int:
    check(args.episodes >= 1, f"--episodes {args.episodes}", "must be >= 1")
    seeds = parse_ints(args.seeds, "--seeds")
    suites = sim_tasks.parse_suites(args.suites)
    out = Path(args.out) if args.out else Path(args.ckpt).with_name(
        "eval_paraphrased.json" if args.paraphrase else "eval.json")
    check(out.parent.is_dir(), f"--out {out}", f"the folder {out.parent} does not exist")
    policy = load_policy(args.ckpt, pick_device(args.device), use_ema=not args.no_ema,
                         exec_steps=args.exec_steps)
    res = evaluate_policy(policy, suites, args.episodes, seeds, paraphrased=args.paraphrase,
                          ckpt=str(args.ckpt))
    print_results(Path(args.ckpt).parent.name, res, out)
    return 0


def llm_flags(q: argparse.ArgumentParser) -> None:
    q.add_argument("--llm-url", default=None, help="OpenAI-compatible base URL, e.g. "
                   "http://127.0.0.1:8000/v1 (env ACVLA_LLM_URL); default: the rule decomposer")
    q.add_argument("--llm-model", default=None, help="model name (env ACVLA_LLM_MODEL)")
    q.add_argument("--llm-key", default=None, help="API key (env ACVLA_LLM_API_KEY; prefer "
                   "the environment, flags show in `ps`)")
    q.add_argument("--llm-timeout", type=float, default=30.0, help="seconds per LLM request")
    q.add_argument("--cache", default=None, help="JSON file of decompositions, read and "
                   "extended, so a dataset is decomposed once")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="acvla.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    q = sub.add_parser("decompose", help="print an instruction's sub-tasks as a JSON array")
    q.add_argument("instruction", nargs="?", default=None, help="the instruction to split")
    q.add_argument("--demos", default=None, help="decompose every instruction of a demo folder")
    llm_flags(q)
    q.set_defaults(func=cmd_decompose)

    q = sub.add_parser("align", help="cut demos into sub-task segments (eq. 2) and report")
    q.add_argument("--demos", default=None, help="folder written by `python sim_tasks.py demos`")
    q.add_argument("--lerobot", default=None, help="a local LeRobot v3 dataset folder instead")
    q.add_argument("--lerobot-state", default="observation.state", help="its state feature")
    q.add_argument("--lerobot-xyz", default="0,1,2", help="state dims of the end-effector xyz")
    q.add_argument("--lerobot-gripper", default="action:6", help="the gripper column, action:N "
                   "or state:N (a command: > 0 closed; an opening: --gripper opening)")
    add_config_flags(q, AlignConfig)
    q.add_argument("--show", type=int, default=None, help="demo index for the timeline")
    q.add_argument("--write", default=None, metavar="OUT", help="with --lerobot: a copy in the new "
                   "folder OUT, sub-tasks in language_persistent (LeRobot 0.6+; subtask rows "
                   "replaced, other styles kept); videos/, images/ hard-linked, the rest copied")
    llm_flags(q)
    q.set_defaults(func=cmd_align)

    q = sub.add_parser("train", help="train a policy (demos generated on first use), then evaluate")
    q.add_argument("--tiny", action="store_true", help="the tiny everything: a one-minute CPU run")
    add_config_flags(q, TrainConfig, TINY)
    q.add_argument("--no-mask", dest="mask_prob", action="store_const", const=0.0,
                   help="no wrist mask: the same as --mask-prob 0")
    add_config_flags(q.add_argument_group("aligner"), AlignConfig)
    q.add_argument("--resume", action="store_true", help="continue OUT/checkpoint.pt exactly")
    q.add_argument("--eval-episodes", type=int, default=None,
                   help="episodes per task after training (default 10, tiny 2; 0 = skip)")
    llm_flags(q)
    q.set_defaults(func=cmd_train)

    q = sub.add_parser("eval", help="roll a checkpoint out in the simulator suites (Table 1)")
    q.add_argument("--ckpt", required=True, help="a checkpoint.pt written by train")
    q.add_argument("--episodes", type=int, default=10, help="episodes per task and seed")
    q.add_argument("--seeds", default="0", help="comma list of evaluation seeds")
    q.add_argument("--suites", default="train,val", help="comma list of suites, or all / train / "
                   "val / ood (ood: the test suites, once per final model)")
    q.add_argument("--no-ema", action="store_true", help="raw weights instead of the EMA")
    q.add_argument("--paraphrase", action="store_true", help="tell every task its instruction in "
                   "LIBERO's other phrasing (one-object suites)")
    q.add_argument("--exec-steps", type=int, default=None,
                   help="actions executed per chunk before re-planning (default: as trained)")
    q.add_argument("--device", default="auto", help="auto (cuda -> mps -> cpu), cpu, cuda, ...")
    q.add_argument("--out", default=None, help="results JSON (default: eval.json next to the "
                   "checkpoint; eval_paraphrased.json with --paraphrase)")
    q.set_defaults(func=cmd_eval)
    return p


def run(command, args) -> int:
    """command(args) -> its exit code; bad input ends in one line and exit 2, Ctrl-C or a kill
    in 'interrupted' and 130, never a traceback (every command line of the project)."""
    warnings.formatwarning = lambda msg, cat, *a, **k: f"warning: {msg}\n"
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, signal.default_int_handler)   # a kill stops as Ctrl-C does
    try:
        return command(args)
    except ValueError as e:        # bad flags, files or data: one clear line, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
