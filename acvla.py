"""acvla.py -- AC-VLA (Action Compositional learning for VLA policies), in one readable file.

The training recipe of the AC-VLA paper, written to be read top to bottom and copied from:

  sec. 3.2.1  collaborative decomposition: an instruction becomes ordered sub-task instructions
              (a rule-based parser that works offline, or any OpenAI-compatible LLM), and a
              proprioceptive aligner cuts each demo at gripper transitions and low-displacement
              chunks (eq. 2), so every sub-instruction gets its own stretch of the trajectory;
  sec. 3.2.2  mixed training: every mini-batch holds a fixed share r of sub-task samples;
  sec. 3.3    state-conditioned asymmetric masking: the wrist view is hidden while the gripper
              holds an object (the "place" phase the aligner labels).

Commands (CPU, a few seconds each):
    python acvla.py decompose "pick up the red cube and place it on the plate"
    python acvla.py decompose "turn on the stove and put the moka pot on it" \\
        --llm-url http://127.0.0.1:8000/v1 --llm-model Qwen2.5-7B-Instruct
    python acvla.py decompose --demos data/demos --cache data/subtasks.json
    python acvla.py align --demos data/demos
    python -m pytest -q test_acvla.py

Shape legend:
    B  batch               T  steps of one demo         H  action horizon (chunk length)
    S  image side          M  steps of all demos, concatenated
    7  state width (ee xyz, ee rpy, finger opening) = action width (dxyz, drpy, gripper cmd)

Conventions (the demo format written by sim_tasks.save_demo):
    control at 20 Hz; observation t is taken before action t, so ee_pose[t] is the pose action
    t starts from. ee_pose xyz in metres (world frame), rpy in radians. actions[t] = delta xyz
    (m/step), delta rpy (rad/step), gripper command (-1 = open, +1 = close).
    A `closed` array is bool, True = gripper closed. A step is in the "place" phase when the
    gripper is closed on the object it is carrying to its target: those are the steps whose
    wrist view the mask hides (sec. 3.3).
"""
from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import re
import socket
import sys
import time
import urllib.error
import urllib.request
import warnings
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# ---- Config ----


@dataclass
class AlignConfig:
    """Settings of the proprioceptive aligner (sec. 3.2.1, eq. 2).

    horizon is the aligner's own H, not the policy's: D(A_t) < eps needs a chunk that lies
    (almost) wholly inside a pause, and the expert pauses 6-8 steps while the fingers move. On
    340 simulator demos, H = 4, 6, 8 put 100% of the boundaries within +-2 steps, H = 10 93.6%,
    H = 16 none (no chunk fits in a pause, so the fitted eps grows past the expert's slow speed).
    opening_threshold: fully open is 0.07 m and fingers on an object stop at its width, so 0.06
    reads 'closed' for any grasped object narrower than 6 cm.
    """

    horizon: int = 6
    """H of eq. 2 for the aligner, in steps; at most the shortest expert pause (see above)"""
    eps: float | None = None
    """displacement threshold epsilon (m/step); None = fit it by two-means on log D (fit_eps)"""
    d_floor: float = 1e-4
    """m/step floor on D before the log in fit_eps, so still chunks (D = 0) stay finite"""
    gripper: str = "command"
    """g: 'command' = actions[:, 6] closed iff > 0; 'opening' = finger opening < threshold"""
    opening_threshold: float = 0.06
    """metres; with gripper='opening', an opening below this reads as closed (see above)"""
    min_run: int = 3
    """debounce: gripper runs shorter than this (steps; 3 = 0.15 s) are flicker, overwritten"""
    use_rpy: bool = False
    """False: displacement of xyz only (m); True: xyz + wrapped rpy, mixing m and rad as eq. 2"""

    def __post_init__(self):
        if self.horizon < 2:
            raise ValueError(f"AlignConfig.horizon={self.horizon}: eq. 2 needs chunks of >= 2 "
                             f"steps; use 4-8 for 20 Hz demos")
        if self.eps is not None and not (self.eps > 0 and math.isfinite(self.eps)):
            raise ValueError(f"AlignConfig.eps={self.eps}: give a positive threshold in m/step, "
                             f"or None to fit it on the demos")
        if not self.d_floor > 0:
            raise ValueError(f"AlignConfig.d_floor={self.d_floor}: must be > 0 (try 1e-4)")
        if self.gripper not in ("command", "opening"):
            raise ValueError(f"AlignConfig.gripper={self.gripper!r}: use 'command' or 'opening'")
        if not self.opening_threshold > 0:
            raise ValueError(f"AlignConfig.opening_threshold={self.opening_threshold}: must be "
                             f"> 0 m (try 0.06)")
        if self.min_run < 1:
            raise ValueError(f"AlignConfig.min_run={self.min_run}: use 1 to switch debouncing "
                             f"off, 3 by default")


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
    """seconds per HTTP attempt (applies to the connect and to each read)"""
    retries: int = 2
    """extra attempts after a timeout, a connection error, HTTP 408/429 or 5xx"""
    backoff_s: float = 1.0
    """seconds slept before retry k (k = 0, 1, ...): backoff_s * 2**k"""

    def __post_init__(self):
        if not re.match(r"^https?://", self.url or ""):
            raise ValueError(f"LLMConfig.url={self.url!r}: give an http(s) base URL such as "
                             f"http://127.0.0.1:8000/v1 (--llm-url or ACVLA_LLM_URL)")
        if not self.model:
            raise ValueError("LLMConfig.model is empty: name the served model "
                             "(--llm-model or ACVLA_LLM_MODEL)")
        if not self.timeout_s > 0:
            raise ValueError(f"LLMConfig.timeout_s={self.timeout_s}: must be > 0 seconds")
        if self.retries < 0 or self.backoff_s < 0:
            raise ValueError("LLMConfig.retries and backoff_s must be >= 0")

    @classmethod
    def from_env(cls, url: str | None = None, model: str | None = None,
                 api_key: str | None = None, **kw) -> "LLMConfig":
        """Flags win over environment: ACVLA_LLM_URL (or OPENAI_BASE_URL), ACVLA_LLM_MODEL,
        ACVLA_LLM_API_KEY (or OPENAI_API_KEY)."""
        env = os.environ
        return cls(url=url or env.get("ACVLA_LLM_URL") or env.get("OPENAI_BASE_URL", ""),
                   model=model or env.get("ACVLA_LLM_MODEL", ""),
                   api_key=api_key or env.get("ACVLA_LLM_API_KEY") or env.get("OPENAI_API_KEY",
                                                                              ""),
                   **kw)


# ---- Data: decomposer (sec. 3.2.1, instruction -> ordered sub-task instructions) ----
#
# The paper asks an LLM for {l_1, ..., l_N}, N chosen by the LLM. Here a decomposer is anything
# with .decompose(instruction) -> list[str]. Sub-task strings are lowercase and follow one
# grammar, the one the simulator's ground-truth sub-tasks use:
#     pick-and-place of X onto Y  ->  "pick up X", "place it <prep> Y"
# where X keeps its spatial qualifier ("the black bowl next to the plate": it tells the policy
# WHICH bowl to grasp), and the place names the target alone: the object is in the gripper, so
# naming it says nothing the policy needs, and it ties the place to the object. Measured: with
# "place the red cube in the tray" a policy took the red cube to the bowl it went to in
# training; the object's words chose the target, not the target's. Any other action (turn on,
# open, close, push) is one sub-task, pronouns resolved.


class DecomposeWarning(UserWarning):
    """A decomposer could not do its best (unparsed instruction, LLM failure) and fell back."""


class Decomposer(Protocol):
    """Splits one instruction into its ordered sub-task instructions (N >= 1, its own choice)."""

    def decompose(self, instruction: str) -> list[str]:
        ...


def check_instruction(instruction) -> str:
    """The instruction with outer and repeated whitespace removed; TypeError / ValueError if bad."""
    if not isinstance(instruction, str):
        raise TypeError(f"an instruction must be a str, got {type(instruction).__name__}: "
                        f"{instruction!r}")
    text = " ".join(instruction.split())
    if not text:
        raise ValueError("empty instruction: nothing to decompose")
    return text


_PICK_VERBS = {"pick", "grab", "grasp", "take", "lift"}
_PLACE_VERBS = {"put", "place", "set", "stack", "drop", "insert"}
_OTHER_VERBS = {"turn", "open", "close", "shut", "push", "pull", "press", "flip", "slide",
                "wipe", "rotate", "switch", "twist", "move"}
_VERBS = _PICK_VERBS | _PLACE_VERBS | _OTHER_VERBS
_CONNECTORS = {"and", "then", ",", ";"}          # words that may join two clauses
_LEADING = {"please", "first", "now", "finally"}  # dropped at the start of a clause
# where the target of a placement starts; longest alternatives first, matched at word bounds
_TARGET_PREP = re.compile(r"\b(on top of|to the (?:left|right|front|back) of|in front of|"
                          r"next to|onto|into|inside|on|in|under|behind|beside)\b")
# a word that starts an object's location qualifier ("the bowl NEXT to the plate")
_QUALIFIER_WORDS = {"between", "next", "near", "on", "in", "inside", "from", "at", "under",
                    "behind", "beside", "by", "to", "above", "below", "atop", "that", "which",
                    "closest", "nearest", "farthest"}
_DETERMINERS = {"the", "a", "an"}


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
    for i, w in enumerate(words):
        nxt = words[i + 1] if i + 1 < len(words) else ""
        if w == "and" and nxt in _DETERMINERS and cur and "between" not in cur:
            parts.append(" ".join(cur))
            cur = []
        else:
            cur.append(w)
    parts.append(" ".join(cur))
    return [p for p in parts if p]


def _singular(noun_phrase: str) -> str:
    """'moka pots' -> 'moka pot', 'boxes' -> 'box' (only the last word; good enough for objects)."""
    words = noun_phrase.split()
    last = words[-1]
    if re.search(r"(x|s|ch|sh)es$", last):
        last = last[:-2]
    elif last.endswith("s") and not last.endswith("ss"):
        last = last[:-1]
    return " ".join(words[:-1] + [last])


class _ParseError(Exception):
    """Internal: why RuleDecomposer gave up on an instruction."""


class RuleDecomposer:
    """Offline decomposer for LIBERO-style phrasing; no model, deterministic.

    Handles clauses joined by 'and' / 'then' / commas, each starting with a verb:
        pick up X [and place it on Y]    put/place/stack X on/in/... Y    put both X and Y in Z
        put both Xs on Z                 turn on / open / close / push ... (one sub-task each)
    'it' means the last noun phrase of the previous clause ("turn on the stove and put the moka
    pot on it" -> on the stove); a bare 'inside' means inside that noun phrase. An instruction it
    cannot parse comes back as the one sub-task [instruction], with a DecomposeWarning.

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
        for tok in tokens:  # a clause starts at a verb that follows a connector
            if tok in _VERBS and cur and cur[-1] in _CONNECTORS:
                while cur and cur[-1] in _CONNECTORS:
                    cur.pop()
                clauses.append(cur)
                cur = []
            cur.append(tok)
        clauses.append(cur)
        subtasks: list[str] = []
        noun_phrases: list[str] = []  # every noun phrase mentioned so far, in order
        for words in clauses:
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
                held = (not new and last is not None
                        and strip_qualifier(last) == strip_qualifier(obj))
                if not held:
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


# The LLM prompt: a system message with the grammar above, then few-shot pairs sent as user /
# assistant turns. The answers are exactly what RuleDecomposer returns (a test checks it), so an
# LLM and the rules write the same kind of sub-task strings.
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
     ["pick up the black bowl between the plate and the ramekin",
      "place it on the plate"]),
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
    """Validate an LLM reply strictly; return its sub-tasks or raise ValueError saying why.

    Accepted: a JSON array (optionally inside one ```json fence) of 1..MAX_SUBTASKS non-empty
    strings, each sharing a content word (an object, a target, a verb like 'turn') with the
    instruction, so a reply about something else is refused. Strings come back lowercase with
    whitespace collapsed and a trailing period removed, like RuleDecomposer's.
    """
    if not isinstance(content, str):
        raise ValueError(f"reply content is {type(content).__name__}, not text")
    text = content.strip()
    fence = re.fullmatch(r"```(?:json)?\s*(.*?)\s*```", text, flags=re.S)
    text = fence.group(1) if fence else text
    try:
        subs = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"reply is not JSON ({e.msg}): {content[:80]!r}") from None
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
    """POST messages to {url}/chat/completions (urllib only); return choices[0].message.content.

    Retries (cfg.retries times, sleeping backoff_s * 2**k) after a timeout, a refused connection,
    HTTP 408/429/5xx; any other HTTP error fails at once. Raises LLMError naming the cause.
    """
    url = cfg.url.rstrip("/")
    url = url if url.endswith("/chat/completions") else url + "/chat/completions"
    body = json.dumps({"model": cfg.model, "messages": messages, "temperature": 0.0,
                       "max_tokens": 256}).encode()
    headers = {"Content-Type": "application/json"}
    if cfg.api_key:
        headers["Authorization"] = f"Bearer {cfg.api_key}"
    cause = ""
    for attempt in range(cfg.retries + 1):
        if attempt:
            time.sleep(cfg.backoff_s * 2 ** (attempt - 1))
        try:
            req = urllib.request.Request(url, data=body, headers=headers, method="POST")
            with urllib.request.urlopen(req, timeout=cfg.timeout_s) as resp:
                reply = json.loads(resp.read().decode("utf-8", errors="replace"))
            try:
                return reply["choices"][0]["message"]["content"]
            except (KeyError, IndexError, TypeError):
                raise LLMError(f"{url}: no choices[0].message.content in the reply") from None
        except urllib.error.HTTPError as e:
            cause = f"HTTP {e.code} from {url}"
            if e.code not in (408, 429) and e.code < 500:
                raise LLMError(cause) from None
        except (TimeoutError, socket.timeout):
            cause = f"no reply from {url} within {cfg.timeout_s:g} s"
        except urllib.error.URLError as e:
            if isinstance(e.reason, (TimeoutError, socket.timeout)):
                cause = f"no reply from {url} within {cfg.timeout_s:g} s"
            else:
                cause = f"cannot reach {url} ({e.reason})"
        except (ConnectionError, OSError) as e:
            cause = f"connection to {url} failed ({e})"
        except json.JSONDecodeError:
            raise LLMError(f"{url}: the HTTP body is not JSON") from None
    raise LLMError(f"{cause}, after {cfg.retries + 1} attempts")


class LLMDecomposer:
    """Decomposer backed by an OpenAI-compatible LLM, falling back to RuleDecomposer on failure.

    Any failure (unreachable server, HTTP error, timeout, prose or malformed reply) warns with a
    DecomposeWarning that names the cause, records it in .fallbacks[instruction] and returns the
    rule-based answer, so a dataset build never stops on the LLM.
    """

    def __init__(self, cfg: LLMConfig, fallback: Decomposer | None = None):
        self.cfg = cfg
        self.fallback = fallback if fallback is not None else RuleDecomposer()
        self.fallbacks: dict[str, str] = {}  # instruction -> why its last call fell back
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
    """Decomposes each instruction once and keeps the answer in a JSON file, for reruns.

    File: {"format": 1, "decomposer": name, "entries": {instruction: [sub-task, ...]}}, written
    atomically after every new entry. A cache written by another decomposer is refused (delete
    it or pick another path). Answers an LLMDecomposer produced by falling back are not stored,
    so the next run asks the LLM again; the rules are deterministic, so results still repeat.
    """

    def __init__(self, inner: Decomposer, path: str | Path):
        self.inner, self.path = inner, Path(path)
        self.name = getattr(inner, "name", type(inner).__name__)
        self.entries: dict[str, list[str]] = {}
        if self.path.exists():
            try:
                data = json.loads(self.path.read_text())
                owner, entries = data["decomposer"], data["entries"]
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                raise ValueError(f"{self.path}: not a decomposition cache ({e}); delete it to "
                                 f"start a new one") from None
            if owner != self.name:
                raise ValueError(f"{self.path} was written by decomposer {owner!r}, not "
                                 f"{self.name!r}; delete it or pass another --cache path")
            self.entries = {k: list(v) for k, v in entries.items()}

    def decompose(self, instruction: str) -> list[str]:
        key = check_instruction(instruction)
        if key in self.entries:
            return list(self.entries[key])
        subs = self.inner.decompose(key)
        if isinstance(self.inner, LLMDecomposer) and key in self.inner.fallbacks:
            return subs                        # a fallback answer: ask the LLM again next run
        self.entries[key] = list(subs)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(json.dumps({"format": 1, "decomposer": self.name,
                                   "entries": self.entries}, indent=1))
        os.replace(tmp, self.path)
        return subs


# ---- Data: proprioceptive aligner (sec. 3.2.1, eq. 2) ----
#
# For a demo with end-effector poses p (T, 6) and gripper states g (T,), eq. 2 reads
#     D(A_t)  = 1/H * sum_{i=1}^{H-1} || p_{t+i} - p_{t+i-1} ||_2       (chunk A_t = steps t..t+H-1)
#     seg(t)  = [ g_t != g_{t-1}  or  D(A_t) < eps ]
# Decisions this implementation makes where the paper is silent:
#   * p is the xyz part of ee_pose by default: rpy jumps by 2 pi where it wraps around, and a
#     norm over metres and radians together has no unit (AlignConfig.use_rpy to include rpy).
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
#   segment  [pick up the cube][place the cube on the plate             ]
#   phase    ppppppppppppppppppPPPPPPPPPPPPPPPPPrrrrrrrrrrrrrrrrrrrrrrrrr   (STEP_PHASES)
#   The last seg(t) run (a chunk past the end, no transition) touches the end: no cut. The
#   cut at 41 ends the place only when another sub-task follows; here the place runs to T.

STEP_PHASES = ("pick", "place", "release", "other")
"""per-step label, int8 index into this: 'pick' = in a pick segment; 'place' = in a place segment
with the gripper closed (carrying: the wrist mask's steps); 'release' = in a place segment after
the gripper opened; 'other' = in a segment of another action (turn on, open, close, ...)"""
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


def step_displacement(poses: np.ndarray, use_rpy: bool = False) -> np.ndarray:
    """(T, 6) poses -> (T,) motion of each action, ||p_{t+1} - p_t||; 0 for the last step.
    xyz only by default; with use_rpy, angle differences are wrapped to (-pi, pi] first."""
    poses = np.asarray(poses, dtype=np.float64)
    diff = np.diff(poses[:, :6] if use_rpy else poses[:, :3], axis=0)      # (T-1, 3 or 6)
    if use_rpy:
        diff[:, 3:] = (diff[:, 3:] + np.pi) % (2 * np.pi) - np.pi
    return np.r_[np.linalg.norm(diff, axis=1), 0.0] if len(poses) else np.zeros(0)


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
    """The displacement threshold and how it was found."""

    eps: float
    """the threshold, m/step"""
    source: str
    """'two-means on log D' or 'given'"""
    still: float = float("nan")
    """centre of the low cluster (exp of its mean log D), m/step"""
    moving: float = float("nan")
    """centre of the high cluster, m/step"""
    n_still: int = 0
    """chunks in the low cluster"""
    n_moving: int = 0
    """chunks in the high cluster"""
    separation: float = float("nan")
    """between-cluster share of the variance of log D (0..1; near 1 = clearly two modes)"""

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
    squared error; the threshold is the midpoint of the two means (it separates the clusters).
    """
    x = np.sort(np.asarray(x, dtype=np.float64))
    n = len(x)
    if n < 2 or x[0] == x[-1]:
        raise ValueError(f"two-means needs at least two distinct values, got {n} value(s) "
                         f"spanning [{x[0] if n else 'nan'}, {x[-1] if n else 'nan'}]")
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
    """Fit eps by two-means on log(max(D, d_floor)) over all chunks given (sec. 3.2.1: 'eps is
    determined via clustering on the training trajectories'). Pass full chunks only."""
    d = np.concatenate([np.asarray(x, dtype=np.float64).ravel() for x in displacements]
                       or [np.zeros(0)])
    d = d[np.isfinite(d)]
    if len(d) < 2:
        raise ValueError(f"fit_eps got {len(d)} chunk displacement(s); need demos of at least "
                         f"H steps, or pass eps explicitly (--eps)")
    try:
        thr, lo, hi, n_lo, sep = two_means_1d(np.log(np.maximum(d, d_floor)))
    except ValueError:
        raise ValueError("every chunk has the same displacement: the demos hold no pause and no "
                         "motion to tell apart; pass eps explicitly (--eps)") from None
    return EpsFit(float(np.exp(thr)), "two-means on log D", float(np.exp(lo)), float(np.exp(hi)),
                  n_lo, len(d) - n_lo, sep)


@dataclass(frozen=True)
class Cut:
    """One sub-task boundary candidate: a merged run of seg(t) = True."""

    step: int
    """first step of what follows (where the hand moves again)"""
    kind: str
    """'close' / 'open' (the run holds that gripper transition), 'still' (low D only), 'mixed'"""
    run: tuple[int, int]
    """first and last t of the run (inclusive)"""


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

    instruction: str
    """the sub-instruction this stretch is paired with"""
    start: int
    """first step"""
    end: int
    """one past the last step"""
    phase: str
    """'pick', 'place' or 'other' (subtask_kind of the instruction)"""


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

    subtasks: list[str]
    """the sub-instructions the demo was aligned to (from a decomposer)"""
    closed: np.ndarray
    """(T,) bool, the binarised, debounced gripper state g used for the cuts"""
    speed: np.ndarray
    """(T,) m/step, ||p_{t+1} - p_t||"""
    disp: np.ndarray
    """(T,) m/step, D(A_t) of eq. 2"""
    cuts: list[Cut]
    """every boundary run found, used or not"""
    segments: list[Segment]
    """one per sub-task, in order, covering 0..T; empty when left out"""
    phase: np.ndarray | None
    """(T,) int8 index into STEP_PHASES; None when left out"""
    reason: str = ""
    """why the demo was left out of the sub-task set; '' when aligned"""

    @property
    def ok(self) -> bool:
        return not self.reason


def gripper_signal(demo: dict, cfg: AlignConfig) -> np.ndarray:
    """(T,) bool closed, binarised and debounced, from the demo's command or finger opening."""
    if cfg.gripper == "command":
        raw = binarise_gripper(np.asarray(demo["actions"])[:, 6], 0.0, closed_above=True)
    else:
        raw = binarise_gripper(demo["gripper"], cfg.opening_threshold, closed_above=False)
    return debounce(raw, cfg.min_run)


def demo_problem(demo: dict, horizon: int) -> str:
    """Why a demo cannot be aligned ('' if it can): empty, shorter than H, NaN/inf arrays."""
    T = len(demo["actions"])
    if T == 0:
        return "empty demo (0 steps)"
    if T < horizon:
        return f"too short: {T} steps < H = {horizon}"
    for key in ("ee_pose", "gripper", "actions"):
        bad = np.flatnonzero(~np.isfinite(np.asarray(demo[key], dtype=np.float64)
                                          .reshape(T, -1)).all(axis=1))
        if len(bad):
            return f"NaN/inf in {key} at {len(bad)} step(s), first {int(bad[0])}"
    return ""


def align_demo(demo: dict, subtasks: list[str] | None, eps: float, cfg: AlignConfig) -> Alignment:
    """Cut one demo (a load_demo dict) into the segments of its sub-instructions."""
    empty = np.zeros(0)
    problem = demo_problem(demo, cfg.horizon) if subtasks else "no usable instruction"
    if problem:
        return Alignment(list(subtasks or []), empty.astype(bool), empty, empty, [], [], None,
                         problem)
    closed = gripper_signal(demo, cfg)                                     # (T,) bool
    speed = step_displacement(demo["ee_pose"], cfg.use_rpy)                # (T,)
    disp = chunk_displacement(speed, cfg.horizon)                          # (T,) D(A_t)
    cuts = find_cuts(closed, speed, disp, eps, cfg.horizon)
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
        try:
            key = check_instruction(instr)
        except (TypeError, ValueError):
            out.append(None)
            continue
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
        ds = []
        for d in demos:
            if not demo_problem(d, cfg.horizon):
                disp = chunk_displacement(step_displacement(d["ee_pose"], cfg.use_rpy),
                                          cfg.horizon)
                ds.append(disp[:len(disp) - cfg.horizon + 1])   # full chunks only
        fit = fit_eps(ds, cfg.d_floor)
    return [align_demo(d, s, fit.eps, cfg) for d, s in zip(demos, subtasks)], fit


def boundary_errors(segments: list[Segment], truth: np.ndarray) -> np.ndarray | None:
    """|predicted - true| boundary steps against a ground-truth per-step sub-task index (T,),
    or None when the counts differ (then no pairing is meaningful)."""
    truth = np.asarray(truth)
    true_b = np.flatnonzero(truth[1:] != truth[:-1]) + 1
    pred_b = np.array([s.start for s in segments[1:]], dtype=np.int64)
    if len(true_b) != len(pred_b):
        return None
    return np.abs(pred_b - true_b)


# ---- Data: datasets (sec. 3.2.2: D_full and D_sub) ----
#
# Every image of every demo is stored once, concatenated over demos: third / wrist are uint8
# (M, S, S, 3). A sample is one row of five integers, never a copy of an image:
#     samples[n] = (step, end, instr, mask, is_sub)
#       step   global index of the observation step t
#       end    global step where the chunk's source stops: the episode end for a full-demo
#              sample, the segment end for a sub-task sample
#       instr  index into instructions (full instructions and sub-instructions together)
#       mask   1 if step t is in a "place" phase (wrist view hidden, sec. 3.3)
#       is_sub 1 for a sub-task sample
# The action chunk A_t = actions[t .. t+H-1]. Where it crosses `end`, the missing steps are
# zero motion with the last gripper command before `end`. So a sub-task sample teaches "finish
# this sub-task and stop": it never shows the next sub-task's motion (e.g. toward a target the
# pick instruction does not name). Past the episode end the same padding means "stay put".
#
#   full demo   |t ------------------------------------------------------------ T|
#   sub-tasks   |pick up X ------ end|place X on Y --------------------------- T|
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

    x_norm = (x - mean) / std. The gripper action dimension keeps mean 0, std 1 (unchanged, it
    is already -1/+1); a std below 1e-6 (a constant dimension) is set to 1 so it cannot blow up.
    Plain lists so that torch.load(..., weights_only=True) reads them back.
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


def unnormalise(x, stats: dict, kind: str):
    """Inverse of normalise, for numpy arrays or torch tensors (policy output -> robot units)."""
    mean = np.asarray(stats[f"{kind}_mean"], np.float32)
    std = np.asarray(stats[f"{kind}_std"], np.float32)
    if isinstance(x, torch.Tensor):
        return x * torch.as_tensor(std, device=x.device) + torch.as_tensor(mean, device=x.device)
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

    third: np.ndarray
    """uint8 (M, S, S, 3) third-person images of all demos, concatenated"""
    wrist: np.ndarray
    """uint8 (M, S, S, 3) wrist images"""
    state: np.ndarray
    """float32 (M, 7) raw state (demo_state)"""
    actions: np.ndarray
    """float32 (M, 7) raw actions"""
    mask: np.ndarray
    """bool (M,) 'place' phase (aligner), or the debounced gripper command for left-out demos"""
    episodes: np.ndarray
    """int64 (E, 2) [start, end) global steps of each kept demo"""
    samples: np.ndarray
    """int64 (n, 5) rows (step, end, instr, mask, is_sub), see SAMPLE_* columns"""
    instructions: list[str]
    """unique instruction strings (full and sub), indexed by samples[:, SAMPLE_INSTR]"""
    stats: dict
    """normalisation statistics (compute_norm_stats), to store in the checkpoint"""
    horizon: int
    """H, the action chunk length"""
    dropped: list[tuple[int, str]]
    """(demo index, reason) of demos not in the dataset at all"""
    left_out: list[tuple[int, str]]
    """(demo index, reason) of kept demos with full-demo samples only (aligner left them out)"""

    def __post_init__(self):
        M = len(self.actions)
        for key in ("third", "wrist", "state", "mask"):
            if len(getattr(self, key)) != M:
                raise ValueError(f"DemoDataset.{key} has {len(getattr(self, key))} steps, "
                                 f"actions has {M}; build it with build_dataset")
        if self.samples.ndim != 2 or self.samples.shape[1] != 5:
            raise ValueError(f"DemoDataset.samples must be (n, 5), got {self.samples.shape}")
        if self.horizon < 1:
            raise ValueError(f"DemoDataset.horizon={self.horizon}: need at least 1 action step")

    @property
    def full_ids(self) -> np.ndarray:
        return np.flatnonzero(self.samples[:, SAMPLE_IS_SUB] == 0)

    @property
    def sub_ids(self) -> np.ndarray:
        return np.flatnonzero(self.samples[:, SAMPLE_IS_SUB] == 1)

    def __len__(self) -> int:
        return len(self.samples)


def build_dataset(demos: list[dict], alignments: list[Alignment], horizon: int,
                  stats: dict | None = None, min_run: int = 3) -> DemoDataset:
    """D_full and D_sub from demos (load_demo dicts) and their alignments (align_demos).

    Demos that are empty, hold NaN/inf, or have no usable instruction are dropped and listed in
    .dropped; demos the aligner left out keep their full-demo samples and are listed in
    .left_out. stats: reuse a checkpoint's (evaluation); None computes them on these demos.
    Memory: the images are copied once into preallocated arrays, 2 * M * S * S * 3 bytes.
    """
    if len(demos) != len(alignments):
        raise ValueError(f"{len(demos)} demos but {len(alignments)} alignments")
    keep, dropped = [], []
    for i, d in enumerate(demos):
        problem = demo_problem(d, 1)
        try:
            check_instruction(d.get("meta", {}).get("instruction"))
        except (TypeError, ValueError):
            problem = problem or "no usable instruction in meta"
        if problem:
            dropped.append((i, problem))
        else:
            keep.append(i)
    if not keep:
        raise ValueError(f"no usable demo among {len(demos)}: "
                         f"{'; '.join(f'demo {i}: {r}' for i, r in dropped[:5])}")
    shape = demos[keep[0]]["third"].shape[1:]
    for i in keep:
        for key in ("third", "wrist"):
            if demos[i][key].shape[1:] != shape:
                raise ValueError(f"demo {i} has {key} images {demos[i][key].shape[1:]}, demo "
                                 f"{keep[0]} has {shape}; regenerate with one --image-size")
    lengths = [len(demos[i]["actions"]) for i in keep]
    M = sum(lengths)
    third = np.empty((M, *shape), np.uint8)                                # (M, S, S, 3)
    wrist = np.empty((M, *shape), np.uint8)                                # (M, S, S, 3)
    state = np.empty((M, STATE_DIM), np.float32)                           # (M, 7)
    actions = np.empty((M, ACTION_DIM), np.float32)                        # (M, 7)
    mask = np.empty(M, bool)                                               # (M,)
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
            mask[sl] = debounce(binarise_gripper(np.asarray(d["actions"])[:, 6], 0.0, True),
                                min_run)
        t = np.arange(offset, offset + T)                                  # (T,) global steps
        full_id = vocab.setdefault(check_instruction(d["meta"]["instruction"]), len(vocab))
        rows.append(np.stack([t, np.full(T, offset + T), np.full(T, full_id), mask[sl],
                              np.zeros(T)], axis=1))
        for s in al.segments if al.ok else []:
            ts = np.arange(offset + s.start, offset + s.end)
            sub_id = vocab.setdefault(s.instruction, len(vocab))
            rows.append(np.stack([ts, np.full(len(ts), offset + s.end), np.full(len(ts), sub_id),
                                  mask[ts], np.ones(len(ts))], axis=1))
        episodes.append((offset, offset + T))
        offset += T
    samples = np.concatenate(rows).astype(np.int64)                        # (n, 5)
    stats = stats if stats is not None else compute_norm_stats(state, actions)
    return DemoDataset(third, wrist, state, actions, mask, np.array(episodes, np.int64), samples,
                       list(vocab), stats, horizon, dropped, left_out)


# ---- Data: mixed sampler and the batch contract (sec. 3.2.2) ----
#
# "At each training step, mini-batches are sampled from D_full and D_sub with a fixed ratio":
# every batch holds exactly n_sub = round(r * B) sub-task samples (Python's round: half to even)
# and B - n_sub full-demo samples. Each pool is walked in a fresh random permutation per pass,
# so every sample is seen once per pass of its pool; r = 0 and r = 1 are the ablation's ends.
#
# Batch contract (what collate returns, what the model is written against):
#   third       torch.uint8   (B, S, S, 3)  third-person image at step t
#   wrist       torch.uint8   (B, S, S, 3)  wrist image at step t (the model masks it)
#   state       torch.float32 (B, 7)        normalised state q_t
#   instr       torch.int64   (B,)          index into dataset.instructions
#   actions     torch.float32 (B, H, 7)     normalised chunk A_t, gripper dim raw (-1 / +1)
#   mask_wrist  torch.bool    (B,)          t is in a "place" phase: hide the wrist view
#   is_sub      torch.bool    (B,)          sub-task sample (sub-instruction, segment chunk)


class MixedSampler:
    """Yields (B,) rows of dataset.samples: round(r * B) from sub_ids, the rest from full_ids."""

    def __init__(self, full_ids: np.ndarray, sub_ids: np.ndarray, batch_size: int, ratio: float,
                 rng: np.random.Generator):
        if not 0.0 <= ratio <= 1.0:
            raise ValueError(f"sub-task ratio r={ratio}: must lie in [0, 1]")
        self.n_sub = round(ratio * batch_size)
        self.n_full = batch_size - self.n_sub
        if self.n_sub and len(sub_ids) == 0:
            raise ValueError(f"r={ratio} asks for {self.n_sub} sub-task samples per batch but "
                             f"there are none (the aligner left every demo out); use r=0")
        if self.n_full and len(full_ids) == 0:
            raise ValueError(f"r={ratio} asks for {self.n_full} full-demo samples per batch "
                             f"but there are none; use r=1")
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

    def __iter__(self):
        while True:
            yield self.next_batch()


def collate(ds: DemoDataset, rows: np.ndarray) -> dict[str, torch.Tensor]:
    """Sample rows (B,) -> the batch dict of the contract above; images copied for B rows only."""
    s = ds.samples[np.asarray(rows, np.int64)]                             # (B, 5)
    steps, ends = s[:, SAMPLE_STEP], s[:, SAMPLE_END]
    chunk = gather_chunks(ds.actions, steps, ends, ds.horizon)             # (B, H, 7) raw
    return {
        "third": torch.from_numpy(ds.third[steps]),                        # (B, S, S, 3) uint8
        "wrist": torch.from_numpy(ds.wrist[steps]),                        # (B, S, S, 3) uint8
        "state": torch.from_numpy(normalise(ds.state[steps], ds.stats, "state")),  # (B, 7)
        "instr": torch.from_numpy(s[:, SAMPLE_INSTR].copy()),              # (B,) int64
        "actions": torch.from_numpy(normalise(chunk, ds.stats, "action")),  # (B, H, 7)
        "mask_wrist": torch.from_numpy(s[:, SAMPLE_MASK] == 1),            # (B,) bool
        "is_sub": torch.from_numpy(s[:, SAMPLE_IS_SUB] == 1),              # (B,) bool
    }


# ---- Model (sec. 3.2.2 and 3.3: a pi0.5-style VLA with a DiT flow-matching head) ----
# Shapes used in this section:
#   B  batch                          S  image side in pixels (64 default)
#   H  action horizon (chunk length)  D  action dim (7: dxyz, drpy, gripper cmd)
#   L  words per instruction (padded) Q  state dim (7: ee xyz, rpy, finger opening)
#   C  prefix width                   Ch action-head width
#   Ni image tokens per camera (1 keypoint token + G*G pooled tokens; 5 by default)
#   Nt text tokens = 1 summary token + L words
#   Np prefix tokens = Ni (third) + Ni (wrist) + Nt (text) + 1 (state)
#   nh attention heads                hd head dim
#
# Inputs (the data section produces exactly this; actions and state arrive normalised):
#   third, wrist  uint8   (B, S, S, 3)   RGB
#   state         float32 (B, Q)
#   tokens        int64   (B, L)         0 = PAD, 1 = UNK, from Tokenizer.encode
#   actions       float32 (B, H, D)      only for flow_loss
#   mask_wrist    bool    (B,)           True = hide every wrist token (paper Sec. 3.3)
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
#   tau ~ p(tau) = Beta((s - tau)/s; 1.5, 1), s = 0.999, as in the pi0 paper (which writes x_tau
#   the same way): density ~ (1 - tau/s)^0.5, falling from 1.5/s at tau = 0 to 0 at tau = s.
#   Why the noisy end: near tau = 0 the velocity ~ E[A | observation] - eps must be read from
#   the observation, which is the hard, conditioning-heavy part for actions; near tau = 1 the
#   input x_tau already pins A down. Why tau <= s: the sampler's last step starts at tau = 1 - 1/K,
#   so V is never queried above s, and there eps is almost invisible in x_tau. Uniform tau
#   (tau_beta_alpha = 1) also works; logit-normal (SD3) favours the middle, made for images.


# ---- Model: word-level tokenizer (vocabulary from the training texts, kept in the checkpoint) ----
PAD_ID, UNK_ID = 0, 1
_SPECIALS = ("<pad>", "<unk>")
_WORD_RE = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")  # runs of letters/digits, or one punctuation mark


class Tokenizer:
    """Lower-case word-level tokenizer; ids 0 = <pad>, 1 = <unk>, then words in sorted order.

    >>> tok = Tokenizer.build(["Put the bowl on the plate.", "pick up the bowl"])
    >>> tok.split("Put the bowl, then stop!")
    ['put', 'the', 'bowl', ',', 'then', 'stop', '!']
    >>> tok.encode(["put the bowl", "the cup"]).tolist()   # 'cup' unknown -> 1, PAD -> 0
    [[7, 8, 3], [8, 1, 0]]
    """

    def __init__(self, vocab: list[str]):
        if tuple(vocab[:2]) != _SPECIALS or len(set(vocab)) != len(vocab):
            raise ValueError(f"vocab must start with {_SPECIALS} and have no duplicates; build one "
                             f"with Tokenizer.build(texts) or load one with Tokenizer.from_list")
        self.vocab = list(vocab)
        self.ids = {w: i for i, w in enumerate(self.vocab)}

    @staticmethod
    def split(text: str) -> list[str]:
        """Lower-case and split into words and single punctuation marks."""
        return _WORD_RE.findall(text.lower())

    @classmethod
    def build(cls, texts: list[str]) -> "Tokenizer":
        """Vocabulary = every word of the training instructions and sub-instructions, sorted."""
        words = sorted({w for t in texts for w in cls.split(t)})
        return cls([*_SPECIALS, *words])

    def __len__(self) -> int:
        return len(self.vocab)

    def encode(self, texts: list[str], length: int | None = None) -> torch.Tensor:
        """(B,) strings -> int64 (B, L), right-padded with PAD; L = longest text, or `length`."""
        rows = [[self.ids.get(w, UNK_ID) for w in self.split(t)] for t in texts]
        longest = max([len(r) for r in rows] + [1])  # at least one column, even for ""
        if length is not None and longest > length:
            raise ValueError(f"an instruction has {longest} words > length={length}; raise "
                             f"PolicyConfig.max_text_len and pass it as length")
        L = length if length is not None else longest
        out = torch.full((len(rows), L), PAD_ID, dtype=torch.long)  # (B, L)
        for i, r in enumerate(rows):
            out[i, :len(r)] = torch.tensor(r, dtype=torch.long)
        return out

    def decode(self, ids: torch.Tensor) -> list[str]:
        """int64 (B, L) -> strings joined by spaces, PAD dropped (punctuation stays split)."""
        return [" ".join(self.vocab[i] for i in row if i != PAD_ID) for row in ids.tolist()]

    def to_list(self) -> list[str]:
        """The vocabulary in id order, for the checkpoint (plain strings, loads weights_only)."""
        return list(self.vocab)

    @classmethod
    def from_list(cls, vocab: list[str]) -> "Tokenizer":
        return cls(vocab)


# ---- Model: config ----
@dataclass
class PolicyConfig:
    vocab_size: int = 64
    """Tokenizer size, len(tokenizer); set it from the tokenizer built on the training texts."""
    max_text_len: int = 24
    """Most words an instruction may have (size of the word position table)."""
    image_size: int = 64
    """Side S of the square camera images, in pixels (32..96)."""
    horizon: int = 8
    """H, actions per chunk predicted at once (action chunking)."""
    action_dim: int = 7
    """D, action size: delta xyz, delta rpy, gripper command."""
    state_dim: int = 7
    """Q, proprio size: ee xyz, rpy, finger opening (normalised by the data section)."""
    cnn_channels: tuple[int, ...] = (16, 32, 64, 128)
    """Output channels of each conv block of a camera encoder."""
    cnn_strides: tuple[int, ...] = (2, 2, 2, 1)
    """Stride of each conv block; 64 px -> 8x8 final map with the defaults."""
    keypoints: int = 32
    """Spatial-softmax keypoints per camera, packed into one image token."""
    pool_grid: int = 2
    """Final feature map average-pooled to pool_grid x pool_grid image tokens per camera."""
    width: int = 128
    """C, width of text encoder and prefix trunk."""
    heads: int = 4
    """Attention heads of text encoder and trunk."""
    text_depth: int = 1
    """Transformer layers over the words alone (they feed FiLM, so they see no image)."""
    trunk_depth: int = 2
    """Bidirectional transformer layers over [third | wrist | text] (the "VLM")."""
    head_width: int = 128
    """Ch, width of the DiT action head."""
    head_depth: int = 2
    """DiT layers; only these run K times per chunk."""
    head_heads: int = 4
    """Attention heads of the DiT action head."""
    mlp_ratio: int = 4
    """Hidden size of every MLP, as a multiple of its width."""
    num_euler_steps: int = 10
    """K, Euler steps from tau = 0 (noise) to tau = 1 (eq. 4)."""
    tau_beta_alpha: float = 1.5
    """alpha of p(tau) = Beta((s - tau)/s; alpha, 1); 1.0 gives uniform tau on [0, s]."""
    tau_max: float = 0.999
    """s, the largest tau drawn in training."""

    def __post_init__(self):
        self.cnn_channels = tuple(int(c) for c in self.cnn_channels)  # lists come back from JSON
        self.cnn_strides = tuple(int(s) for s in self.cnn_strides)
        if not 32 <= self.image_size <= 96:
            raise ValueError(f"image_size={self.image_size}: use 32..96 (resize images in the "
                             f"data section, or change cnn_strides and relax this check)")
        if len(self.cnn_channels) != len(self.cnn_strides) or not self.cnn_channels:
            raise ValueError("cnn_channels and cnn_strides need one entry per conv block each")
        side = self.image_size
        for s in self.cnn_strides:
            side = (side + 1) // s if s > 1 else side  # conv 3x3, padding 1
        if side < self.pool_grid:
            raise ValueError(f"final feature map {side}x{side} is smaller than pool_grid="
                             f"{self.pool_grid}; use fewer stride-2 blocks or larger images")
        for w, h, name in ((self.width, self.heads, "width/heads"),
                           (self.head_width, self.head_heads, "head_width/head_heads")):
            if w % h:
                raise ValueError(f"{name} = {w}/{h}: the width must be divisible by the heads")
        if min(self.vocab_size - 2, self.max_text_len, self.horizon, self.action_dim,
               self.state_dim, self.keypoints, self.pool_grid, self.trunk_depth,
               self.head_depth, self.num_euler_steps) < 1 or self.text_depth < 0:
            raise ValueError("sizes must be >= 1 (text_depth >= 0, vocab_size >= 3)")
        if not (0 < self.tau_max <= 1 and self.tau_beta_alpha > 0):
            raise ValueError("need 0 < tau_max <= 1 and tau_beta_alpha > 0")

    @property
    def image_tokens(self) -> int:
        """Ni, tokens per camera: one keypoint token + pool_grid^2 pooled tokens."""
        return 1 + self.pool_grid ** 2

    @classmethod
    def tiny(cls, **overrides) -> "PolicyConfig":
        """A much smaller, faster model for tests and smoke runs (the one size dial). Same
        horizon and input sizes as the default, so the data contract does not change."""
        small = dict(cnn_channels=(16, 32, 32), cnn_strides=(2, 2, 2), keypoints=16, width=64,
                     heads=2, trunk_depth=1, head_width=64, head_heads=2, head_depth=1,
                     mlp_ratio=2)
        return cls(**{**small, **overrides})


# ---- Model: building blocks (attention, transformer block, FiLM camera encoder, DiT block) ----
def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_mask: torch.Tensor,
           return_weights: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Softmax attention with a boolean key mask (True = may attend), heads already split.

    q (B, nh, Nq, hd), k and v (B, nh, Nk, hd), key_mask (B, 1, 1, Nk) -> (B, nh, Nq, hd).
    return_weights=True computes the same softmax(q k^T / sqrt(hd)) explicitly and also returns
    the weights (B, nh, Nq, Nk); a masked key gets weight exactly 0 in both paths.
    """
    if not return_weights:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask), None
    scores = (q @ k.transpose(-2, -1)) * q.shape[-1] ** -0.5  # (B, nh, Nq, Nk)
    weights = scores.masked_fill(~key_mask, float("-inf")).softmax(-1)  # (B, nh, Nq, Nk)
    return weights @ v, weights  # (B, nh, Nq, hd)


def split_heads(x: torch.Tensor, n: int, nh: int) -> tuple[torch.Tensor, ...]:
    """(B, N, n*nh*hd) -> n tensors (B, nh, N, hd): e.g. n = 3 for a fused q, k, v projection."""
    B, N, W = x.shape
    return x.view(B, N, n, nh, W // (n * nh)).permute(2, 0, 3, 1, 4).unbind(0)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(B, nh, N, hd) -> (B, N, nh*hd)"""
    B, nh, N, hd = x.shape
    return x.transpose(1, 2).reshape(B, N, nh * hd)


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
        a, _ = attend(q, k, v, key_mask)  # (B, nh, N, hd)
        x = x + self.proj(merge_heads(a))  # (B, N, C)
        return x + self.mlp(self.norm2(x))  # (B, N, C)


class TextEncoder(nn.Module):
    """Word embeddings + text_depth transformer layers over the words alone.

    Returns the text tokens for the trunk and for the FiLM reader (FiLMReader). A learned
    summary token is prepended so that even an all-PAD row has one valid key (no NaN).
    """

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        C = cfg.width
        self.embed = nn.Embedding(cfg.vocab_size, C, padding_idx=PAD_ID)
        self.pos = nn.Parameter(torch.randn(cfg.max_text_len, C) * 0.02)
        self.summary = nn.Parameter(torch.randn(1, 1, C) * 0.02)
        self.blocks = nn.ModuleList(Block(C, cfg.heads, cfg.mlp_ratio)
                                    for _ in range(cfg.text_depth))
        self.max_len = cfg.max_text_len

    def forward(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens (B, L) -> text (B, Nt, C), valid (B, Nt) bool"""
        B, L = tokens.shape
        if L > self.max_len:
            raise ValueError(f"{L} words > max_text_len={self.max_len}; raise max_text_len")
        words = self.embed(tokens) + self.pos[:L]  # (B, L, C)
        x = torch.cat([self.summary.expand(B, -1, -1), words], dim=1)  # (B, Nt, C)
        valid = torch.cat([tokens.new_ones(B, 1, dtype=torch.bool), tokens != PAD_ID], 1)  # (B, Nt)
        for blk in self.blocks:
            x = blk(x, valid[:, None, None, :])  # (B, Nt, C)
        return x, valid


class FiLMReader(nn.Module):
    """The instruction vector that FiLM-conditions the cameras, read from the words by one
    attention whose query is the proprio state (the finger opening, by default).

    Why not the mean over words: a pooled sentence is one vector per instruction, so a new
    (object, target) pair is a new vector the CNNs never saw. Measured: a policy conditioned on
    the mean took "put the red cube in the tray" to the red cube's trained bowl, and did the same
    with the sub-instruction "place the red cube in the tray", yet followed the trained sentence
    "put the blue cylinder in the tray" to the tray while holding the red cube. With the query
    set by the gripper, the open hand can read the object's words and the closed hand the target's
    (with target-only place sub-instructions: Goal-OOD 0 -> 67%, 20 episodes per task; README).
    """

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
        a, _ = attend(q, k, v, valid[:, None, None, :])  # (B, nh, 1, hd)
        return merge_heads(a)[:, 0]  # (B, C)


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
    h = relu(GroupNorm(conv(h)) * (1 + gamma) + beta). Without it the network learned the motion
    but not WHICH object and target the words name; with it, the image features themselves are
    selected by the words before any attention. gamma = beta = 0 at init (identity FiLM).
    """

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        chans = (3, *cfg.cnn_channels)
        self.convs = nn.ModuleList(nn.Conv2d(ci, co, 3, stride=s, padding=1)
                                   for ci, co, s in zip(chans[:-1], chans[1:], cfg.cnn_strides))
        # no affine: FiLM's (1 + gamma, beta), whose bias is learned, is the affine (one pass less)
        self.norms = nn.ModuleList(nn.GroupNorm(min(8, co // 4), co, affine=False)
                                   for co in chans[1:])
        self.film = nn.Linear(cfg.width, 2 * sum(chans[1:]))  # all blocks' gamma, beta at once
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        self.split = [2 * co for co in chans[1:]]
        c_out, G = chans[-1], cfg.pool_grid
        self.keypoints = SpatialSoftmax(c_out, cfg.keypoints)
        self.kp_token = nn.Linear(2 * cfg.keypoints, cfg.width)
        self.pool_token = nn.Linear(c_out, cfg.width)
        self.grid = G

    def forward(self, img: torch.Tensor, film_vec: torch.Tensor) -> torch.Tensor:
        """img uint8 (B, S, S, 3), film_vec (B, C) -> image tokens (B, Ni, C)"""
        if img.dtype != torch.uint8 or img.dim() != 4 or img.shape[-1] != 3:
            raise TypeError(f"camera images must be uint8 (B, S, S, 3) RGB as stored in the demo "
                            f"files, got {img.dtype} {tuple(img.shape)}")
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

    def forward(self, x, mod, prefix_k, prefix_v, key_mask, return_attn=False):
        """x (B, H, Ch), mod (B, 6*Ch), prefix_k/v (B, nh, Np, hd), key_mask (B, 1, 1, Np+H)
        -> x (B, H, Ch), attention weights (B, nh, H, Np+H) or None"""
        shift1, scale1, gate1, shift2, scale2, gate2 = mod[:, None].chunk(6, dim=-1)  # (B,1,Ch)
        h = self.norm1(x) * (1 + scale1) + shift1  # (B, H, Ch)
        q, k, v = split_heads(self.qkv(h), 3, self.heads)  # 3 x (B, nh, H, hd)
        k = torch.cat([prefix_k, k], dim=2)  # (B, nh, Np+H, hd)
        v = torch.cat([prefix_v, v], dim=2)  # (B, nh, Np+H, hd)
        a, w = attend(q, k, v, key_mask, return_attn)  # (B, nh, H, hd)
        x = x + gate1 * self.proj(merge_heads(a))  # (B, H, Ch)
        h = self.norm2(x) * (1 + scale2) + shift2  # (B, H, Ch)
        return x + gate2 * self.mlp(h), w  # (B, H, Ch)


# ---- Model: the policy ----
@dataclass
class Prefix:
    """Everything the action head needs, computed once per chunk (openpi's KV cache)."""
    tokens: torch.Tensor
    """(B, Np, C) trunk outputs [third | wrist | text] followed by the state token."""
    key_mask: torch.Tensor
    """(B, Np) bool, True = the head may attend to this token (False: PAD, masked wrist)."""
    kv: list[tuple[torch.Tensor, torch.Tensor]]
    """Per DiT layer, the prefix keys and values (B, nh, Np, hd), projected once."""
    head_mask: torch.Tensor
    """(B, 1, 1, Np+H) bool, the head's key mask: key_mask, then H ones for the action tokens."""


def sample_tau(n: int, cfg: PolicyConfig, generator: torch.Generator) -> torch.Tensor:
    """tau ~ Beta((s - tau)/s; alpha, 1) (pi0 paper), i.e. tau = s * (1 - u), u ~ Beta(alpha, 1).

    Beta(alpha, 1) has CDF u^alpha, so u = U^(1/alpha) with U uniform: exact, and it takes the
    generator (torch.distributions.Beta does not). Returns (n,) on the generator's device.
    """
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

    # -- groups of head keys, for attention analysis -------------------------------------------
    def token_groups(self, num_words: int) -> dict[str, slice]:
        """Slices of the head's keys [prefix | actions] per group, for L = num_words."""
        Ni, Nt = self.cfg.image_tokens, 1 + num_words
        ends = dict(third=Ni, wrist=2 * Ni, text=2 * Ni + Nt, state=2 * Ni + Nt + 1)
        ends["actions"] = ends["state"] + self.cfg.horizon
        starts = [0, *list(ends.values())[:-1]]
        return {g: slice(s, e) for (g, e), s in zip(ends.items(), starts)}

    # -- prefix: once per chunk ----------------------------------------------------------------
    def encode_prefix(self, third, wrist, state, tokens, mask_wrist=None) -> Prefix:
        """third/wrist uint8 (B,S,S,3), state (B,Q), tokens (B,L), mask_wrist bool (B,) or None
        -> Prefix(tokens (B, Np, C), key_mask (B, Np), kv, head_mask)."""
        B, Ni = tokens.shape[0], self.cfg.image_tokens
        if mask_wrist is None:  # never masked at inference unless asked (paper Sec. 3.3)
            mask_wrist = torch.zeros(B, dtype=torch.bool, device=tokens.device)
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
        key_mask = torch.cat([key_mask, key_mask.new_ones(B, 1)], dim=1)  # (B, Np)
        kv = split_heads(self.prefix_kv(x), 2 * self.cfg.head_depth, self.cfg.head_heads)
        kv = list(zip(kv[0::2], kv[1::2]))  # depth x (k, v), each (B, nh, Np, hd)
        head_mask = torch.cat([key_mask, key_mask.new_ones(B, self.cfg.horizon)], 1)  # (B,Np+H)
        return Prefix(x, key_mask, kv, head_mask[:, None, None, :])

    # -- action head: K times per chunk --------------------------------------------------------
    def velocity(self, prefix: Prefix, x_tau: torch.Tensor, tau: torch.Tensor,
                 return_attn: bool = False):
        """V_theta(phi, x_tau, q): x_tau (B, H, D), tau (B,) -> velocity (B, H, D).

        return_attn=True also returns a list (one per DiT layer) of attention weights
        (B, nh, H, Np+H), computed by the same attention as the plain call (see attend).
        """
        return self.head_forward(prefix, x_tau, self.time_conditioning(tau), return_attn)

    def time_conditioning(self, tau: torch.Tensor) -> torch.Tensor:
        """tau (B,) -> every DiT layer's adaLN shift/scale/gate (B, depth*6*Ch + 2*Ch).

        Depends on tau only, so the sampler computes it for all K steps in one call."""
        c = self.time_mlp(time_embedding(tau, self.cfg.head_width))  # (B, Ch)
        return self.adaln(F.silu(c))  # (B, depth*6*Ch + 2*Ch)

    def head_forward(self, prefix: Prefix, x_tau: torch.Tensor, cond: torch.Tensor,
                     return_attn: bool = False):
        """The DiT head given time_conditioning(tau): x_tau (B, H, D) -> velocity (B, H, D)."""
        mods = cond.split(6 * self.cfg.head_width, dim=-1)  # depth x (B, 6Ch), then (B, 2Ch)
        x = self.action_in(x_tau) + self.action_pos  # (B, H, Ch)
        attn = []
        for blk, mod, (pk, pv) in zip(self.head, mods, prefix.kv):
            x, w = blk(x, mod, pk, pv, prefix.head_mask, return_attn)  # (B, H, Ch)
            attn.append(w)
        shift, scale = mods[-1][:, None].chunk(2, dim=-1)  # 2 x (B, 1, Ch)
        v = self.action_out(self.final_norm(x) * (1 + scale) + shift)  # (B, H, D)
        return (v, attn) if return_attn else v

    # -- training: eq. 3 -----------------------------------------------------------------------
    def flow_loss(self, batch: dict, generator: torch.Generator) -> torch.Tensor:
        """batch: third, wrist, state, tokens, actions (B,H,D), mask_wrist (B,) -> scalar loss.

        Eq. 3 averaged over batch, horizon and action dims (a constant rescale of ||.||^2).
        """
        A = batch["actions"]  # (B, H, D)
        prefix = self.encode_prefix(batch["third"], batch["wrist"], batch["state"],
                                    batch["tokens"], batch.get("mask_wrist"))
        tau = sample_tau(A.shape[0], self.cfg, generator).to(A)  # (B,)
        eps = torch.randn(A.shape, generator=generator, device=generator.device).to(A)  # (B,H,D)
        t = tau[:, None, None]  # (B, 1, 1)
        x_tau = t * A + (1 - t) * eps  # (B, H, D)   tau = 0 noise, tau = 1 data
        v = self.velocity(prefix, x_tau, tau)  # (B, H, D)
        return F.mse_loss(v, A - eps)  # target u = A - eps

    def forward(self, batch: dict, generator: torch.Generator) -> torch.Tensor:
        """The training loss, so that DistributedDataParallel's forward hooks see every step."""
        return self.flow_loss(batch, generator)

    # -- inference: eq. 4 ----------------------------------------------------------------------
    @torch.inference_mode()
    def sample_actions(self, third, wrist, state, tokens, mask_wrist=None,
                       generator: torch.Generator | None = None,
                       num_steps: int | None = None, attn_out: list | None = None,
                       noise: torch.Tensor | None = None) -> torch.Tensor:
        """K-step Euler from noise at tau = 0 to tau = 1 (eq. 4) -> actions (B, H, D).

        noise (B, H, D): the starting point x_0, drawn from `generator` when None. The prefix
        is encoded once; only the DiT head runs K times. attn_out: a list that gets,
        per Euler step, the head's attention weight on each key (B, Np+H), averaged over layers,
        heads and action queries (the paper averages DiT maps over layers, Sec. 3.3).
        """
        K = num_steps or self.cfg.num_euler_steps
        B, dev = tokens.shape[0], tokens.device
        prefix = self.encode_prefix(third, wrist, state, tokens, mask_wrist)
        shape = (B, self.cfg.horizon, self.cfg.action_dim)
        if noise is None:
            gen_dev = generator.device if generator is not None else dev
            noise = torch.randn(shape, generator=generator, device=gen_dev)
        if noise.shape != shape:
            raise ValueError(f"noise {tuple(noise.shape)}: expected x_0 of shape {shape}")
        x = noise.to(prefix.tokens)  # (B, H, D)
        # tau_k = k / K on an exact grid (no drift from summing 1/K); the time conditioning of
        # all K steps in one batched call, since it depends on tau alone
        tau = (torch.arange(K, device=dev, dtype=x.dtype) / K).repeat_interleave(B)  # (K*B,)
        cond = self.time_conditioning(tau).view(K, B, -1)  # (K, B, depth*6*Ch + 2*Ch)
        for k in range(K):
            v = self.head_forward(prefix, x, cond[k], return_attn=attn_out is not None)
            if attn_out is not None:
                v, attn = v
                attn_out.append(torch.stack(attn).mean(dim=(0, 2, 3)))  # (B, Np+H)
            x = x + (1.0 / K) * v  # (B, H, D)  eq. 4
        return x

    # -- attention analysis: where does the action head look? -----------------------------------
    @torch.inference_mode()
    def head_attention_by_group(self, prefix: Prefix, x_tau: torch.Tensor,
                                tau: torch.Tensor) -> dict[str, torch.Tensor]:
        """Attention mass of the DiT head per key group, averaged over layers, heads and action
        queries (as the paper averages DiT maps over layers, Sec. 3.3) -> {group: (B,)}.
        Per-token maps: velocity(..., return_attn=True)."""
        _, attn = self.velocity(prefix, x_tau, tau, return_attn=True)
        w = torch.stack(attn).mean(dim=(0, 2, 3))  # (B, Np+H)
        L = prefix.tokens.shape[1] - 2 * self.cfg.image_tokens - 2
        return {g: w[:, s].sum(-1) for g, s in self.token_groups(L).items()}


# ---- Model: benchmark (inference latency and training throughput) ----
def random_model_batch(cfg: PolicyConfig, B: int, g: torch.Generator, L: int = 12) -> dict:
    """Random inputs that follow the data contract (for benchmarks and tests)."""
    S = cfg.image_size
    return dict(third=torch.randint(0, 256, (B, S, S, 3), generator=g, dtype=torch.uint8),
                wrist=torch.randint(0, 256, (B, S, S, 3), generator=g, dtype=torch.uint8),
                state=torch.randn(B, cfg.state_dim, generator=g),
                tokens=torch.randint(2, cfg.vocab_size, (B, L), generator=g),
                actions=torch.randn(B, cfg.horizon, cfg.action_dim, generator=g),
                mask_wrist=torch.rand(B, generator=g) < 0.3)


def _bench_median(xs: list[float]) -> float:
    return sorted(xs)[len(xs) // 2]


def bench_model(cfg: PolicyConfig, batch: int = 32, iters: int = 20,
                threads: int | None = None) -> dict:
    """Time the default use of the model on random inputs -> dict(
        params               parameter count,
        ms_per_chunk         sample_actions at batch 1 with K Euler steps (median of 5*iters),
        train_samples_per_s  batch / (flow_loss forward + backward + AdamW step), median of iters).
    threads sets torch.set_num_threads for the call (restored after). Other jobs on the same
    cores inflate both numbers a lot (two OpenMP threads wait on each other), so bench alone."""
    old_threads = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        g = torch.Generator().manual_seed(0)
        model = VLAPolicy(cfg)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        one = random_model_batch(cfg, 1, g)
        lat = []
        for _ in range(5 + 5 * iters):  # the first 5 warm up allocator and kernels
            t0 = time.perf_counter()
            model.sample_actions(one["third"], one["wrist"], one["state"], one["tokens"],
                                 generator=g)
            lat.append(time.perf_counter() - t0)
        data = random_model_batch(cfg, batch, g)
        step = []
        for _ in range(3 + iters):
            t0 = time.perf_counter()
            loss = model.flow_loss(data, g)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step.append(time.perf_counter() - t0)
        return dict(params=sum(p.numel() for p in model.parameters()),
                    ms_per_chunk=1e3 * _bench_median(lat[5:]),
                    train_samples_per_s=batch / _bench_median(step[3:]))
    finally:
        torch.set_num_threads(old_threads)


# ---- Training ----
# One run: demos (generated by the simulator's scripted expert if the folder is empty) ->
# decompose -> align -> D_full + D_sub -> mixed mini-batches -> flow-matching loss (eq. 3) with
# the wrist mask on "place" samples (sec. 3.3) -> AdamW, warmup + cosine -> EMA -> checkpoint.
# Every random draw comes from generators seeded by (seed, step) or by the seed alone, so a run
# resumed from a checkpoint continues exactly as if it had never stopped.
CKPT_FORMAT = "acvla-checkpoint-2"   # 2: FiLM reads the words with a state query (FiLMReader)


@dataclass
class TrainConfig:
    """One training run. `--tiny` swaps in tiny_train_config(): the one size dial."""

    demos: str = "data/demos"
    """demo folder; generated with the simulator's expert when it has no index.json"""
    episodes: int = 30
    """expert demos per training task, when the folder is generated"""
    image_size: int = 64
    """camera images are S x S pixels"""
    steps: int = 12000
    """optimiser steps (18-28 CPU-minutes; with the previous model 8000 gave In-D 74.3%, 12000
    90.3%, 25 episodes per task; README's status table)"""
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
    mask: bool = True
    """hide the wrist view for "place"-phase samples in training (sec. 3.3)"""
    mask_prob: float = 0.5
    """chance that a "place"-phase sample is masked; 1.0 masks them all (see model_batch)"""
    proprio: str = "gripper"
    """state the policy sees: 'gripper' (finger opening only) or 'full' (+ ee pose); see policy_state"""
    state_noise: float = 0.2
    """std of Gaussian noise added to the normalised state in training (see model_batch)"""
    image_shift: int = 0
    """random shift of each training image by up to this many pixels (0 = off; see model_batch)"""
    horizon: int = 8
    """H, actions per predicted chunk"""
    exec_steps: int = 2
    """actions of each chunk executed open-loop before re-planning (rollouts only): 2 of 8,
    not 4, lets each chunk correct the drift of the last sooner ("no grasp" 17 -> 7 episodes
    in the one-object suites on one checkpoint; In-D 73.1 -> 80.2%, within evaluation noise)"""
    seed: int = 0
    """seeds demos, init, batches and noise"""
    out: str = "runs/default"
    """run folder: checkpoint.pt, train_log.jsonl, eval.json"""
    device: str = "auto"
    """auto (cuda -> mps -> cpu), or a torch device string"""
    log_every: int = 100
    """steps between progress lines"""
    ckpt_every: int = 1000
    """steps between checkpoints (one is always written at the end)"""
    tiny: bool = False
    """tiny model (PolicyConfig.tiny); set by --tiny"""

    def __post_init__(self):
        if self.steps < 1 or self.batch_size < 1 or self.episodes < 1:
            raise ValueError("steps, batch_size and episodes must be >= 1")
        if not 0.0 <= self.sub_ratio <= 1.0:
            raise ValueError(f"--sub-ratio {self.sub_ratio}: a share between 0 and 1")
        if not 1 <= self.exec_steps <= self.horizon:
            raise ValueError(f"--exec-steps {self.exec_steps}: between 1 and the horizon "
                             f"{self.horizon}")
        if not 0.0 < self.mask_prob <= 1.0:
            raise ValueError(f"--mask-prob {self.mask_prob}: a probability in (0, 1]; use "
                             f"--no-mask to switch masking off")
        if self.proprio not in PROPRIO:
            raise ValueError(f"--proprio {self.proprio!r}: choose from {', '.join(PROPRIO)}")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"--ema {self.ema}: a decay in [0, 1), e.g. 0.999; 0 = off")

    def policy_config(self, vocab_size: int, max_text_len: int) -> PolicyConfig:
        make = PolicyConfig.tiny if self.tiny else PolicyConfig
        return make(vocab_size=vocab_size, max_text_len=max_text_len, image_size=self.image_size,
                    horizon=self.horizon)


def tiny_train_config(**overrides) -> TrainConfig:
    """`train --tiny`: every size at once, so the whole recipe runs in ~2 CPU-minutes."""
    small = dict(demos="data/demos_tiny", episodes=6, image_size=32, steps=600, batch_size=32,
                 warmup=50, ema=0.99, horizon=4, exec_steps=2, out="runs/tiny", log_every=50,
                 ckpt_every=300, tiny=True)
    return TrainConfig(**{**small, **overrides})


def set_seed(seed: int) -> None:
    """Seed the global generators once (model init); every sampler gets its own generator."""
    np.random.seed(seed)
    torch.manual_seed(seed)


def pick_device(name: str = "auto") -> torch.device:
    if name != "auto":
        return torch.device(name)
    if torch.cuda.is_available():
        return torch.device("cuda")
    if getattr(torch.backends, "mps", None) and torch.backends.mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up to cfg.lr, then cosine decay to cfg.lr / 10 at cfg.steps."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * (0.1 + 0.45 * (1 + math.cos(math.pi * min(1.0, progress))))


def prepare_dataset(cfg: TrainConfig, decomposer: Decomposer, log=print) -> DemoDataset:
    """Demos (generated once, cached on disk) -> decomposition -> alignment -> dataset."""
    import sim_tasks  # lazy: the data section above never needs the simulator
    folder = Path(cfg.demos)
    if not (folder / "index.json").exists():
        log(f"generating {cfg.episodes} expert demos per task into {folder} ...")
        sim_tasks.generate_demos(folder, sim_tasks.TRAIN_SUITES, cfg.episodes, cfg.image_size,
                                 cfg.seed, log=log)
    demos = sim_tasks.load_demo_dir(folder)
    noise = demos[0]["meta"].get("action_noise", 0.0) if demos else sim_tasks.DEMO_ACTION_NOISE
    if noise != sim_tasks.DEMO_ACTION_NOISE:
        warnings.warn(f"{folder}: demos made with action noise {noise} m, the benchmark's is "
                      f"{sim_tasks.DEMO_ACTION_NOISE} m (sim_tasks.run_expert); delete the folder "
                      f"to regenerate them, or expect other numbers than README's")
    if demos and demos[0]["third"].shape[1] != cfg.image_size:
        raise ValueError(f"{folder} holds {demos[0]['third'].shape[1]} px demos but "
                         f"--image-size is {cfg.image_size}; use another --demos folder")
    subtasks = decompose_demos(demos, decomposer)
    alignments, fit = align_demos(demos, subtasks, AlignConfig())
    ds = build_dataset(demos, alignments, cfg.horizon)
    log(f"{len(demos)} demos, {len(ds.actions)} steps; {fit}")
    log(f"aligned {len(demos) - len(ds.left_out) - len(ds.dropped)} demos, left out "
        f"{len(ds.left_out)} (full-demo samples only), dropped {len(ds.dropped)}; "
        f"{len(ds.full_ids)} full-demo and {len(ds.sub_ids)} sub-task samples")
    return ds


PROPRIO = ("gripper", "full")


def policy_state(state: torch.Tensor, proprio: str) -> torch.Tensor:
    """(B, 7) normalised state -> what the policy sees: with 'gripper', the ee pose is zeroed.

    Why the default hides the ee pose: in a fixed layout the pose time-stamps the demo, and the
    policy reads its next action off it instead of off the images. Measured here: a policy fed
    the full state predicted the expert's chunk from the demo's own state, and a stall from a
    state 1 cm away with the same images; swapping in the demo state alone fixed the prediction.
    """
    if proprio == "full":
        return state
    keep = torch.zeros(state.shape[-1], dtype=state.dtype, device=state.device)
    keep[-1] = 1.0                                                         # the finger opening
    return state * keep


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """(B, S, S, 3) uint8 -> the same images moved by up to `pad` pixels (edge pixels repeat)."""
    if pad == 0:
        return images
    B, S = images.shape[:2]
    padded = F.pad(images.permute(0, 3, 1, 2).float(), (pad,) * 4, mode="replicate")  # (B,3,S+2p,S+2p)
    dx, dy = torch.randint(0, 2 * pad + 1, (2, B), generator=generator, device=generator.device).tolist()
    out = torch.stack([padded[b, :, dy[b]:dy[b] + S, dx[b]:dx[b] + S] for b in range(B)])  # (B,3,S,S)
    return out.permute(0, 2, 3, 1).to(torch.uint8)


def model_batch(batch: dict, instr_tokens: torch.Tensor, cfg: TrainConfig,
                generator: torch.Generator, device) -> dict:
    """collate() output -> the model's inputs: token ids looked up, augmentations and the wrist
    mask drawn from `generator` (so a resumed run draws the same ones).

    Why the augmentations: every demo of a task starts from nearly the same layout, so the state
    and the pixels almost time-stamp a trajectory, and a policy trained on them alone learns a
    lookup table: 7 mm off the demonstrated path, its next chunk was garbage (it closed the
    gripper in mid-air). Noise on the state pushes it to act from what it sees; on its own that
    was not enough here, hiding the pose was (policy_state), and the demos' DART perturbations
    (sim_tasks.run_expert) gave it the corrections. Image shifts are off by default: at 64 px one
    pixel of the third-person view is ~7 mm of table, so a 2 px shift blurs the very offset the
    grasp needs (In-D 53.8% without vs 49.2% with, 10 episodes per task: noise-level, and faster).

    A "place"-phase sample has its wrist view hidden with probability cfg.mask_prob. Why not
    always: inference is unchanged (sec. 3.3), so at test time the model sees the wrist view in
    every place phase; if training never showed it one, that input is out of distribution.
    Measured here: with mask_prob = 1 and the wrist visible at inference, a trained policy stops
    moving as soon as it has grasped. Masking half the place samples keeps the pressure to ground
    placement in the third-person view and the words, and shows the model the input it will get.
    """
    B = len(batch["instr"])
    g_dev = generator.device
    state = batch["state"] + cfg.state_noise * torch.randn(batch["state"].shape, generator=generator,
                                                            device=g_dev).cpu()
    state = policy_state(state, cfg.proprio)
    draw = torch.rand(B, generator=generator, device=g_dev).cpu()
    mask_prob = cfg.mask_prob if cfg.mask else 0.0
    return {"third": random_shift(batch["third"], cfg.image_shift, generator).to(device),
            "wrist": random_shift(batch["wrist"], cfg.image_shift, generator).to(device),
            "state": state.to(device),                                          # (B, 7)
            "actions": batch["actions"].to(device),                             # (B, H, 7)
            "tokens": instr_tokens[batch["instr"]].to(device),                  # (B, L)
            "mask_wrist": (batch["mask_wrist"] & (draw < mask_prob)).to(device)}  # (B,)


def save_checkpoint(path: Path, **payload) -> None:
    """Atomic: write a temp file, then rename it over the old one, so a crash loses nothing."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": CKPT_FORMAT, **payload}, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    """torch.load with weights_only=True, and a clear error for a wrong or damaged file."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"no checkpoint at {path}; train one with `python acvla.py train`")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # pickle, zip and torch raise many types for a damaged file
        raise ValueError(f"{path}: not a readable checkpoint ({type(e).__name__}: {e}); it may "
                         f"be truncated, retrain or resume from an older copy") from None
    if not isinstance(ck, dict) or ck.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path}: not an {CKPT_FORMAT} file (format "
                         f"{ck.get('format') if isinstance(ck, dict) else type(ck).__name__!r}); "
                         f"another version of acvla.py wrote it: retrain, or move it away")
    return ck


NOT_RECIPE = ("out", "device", "log_every", "ckpt_every")   # TrainConfig fields that change no result
ROLLOUT_ONLY = ("exec_steps",)                              # ... that change rollouts, not weights
NOT_WEIGHTS = NOT_RECIPE + ROLLOUT_ONLY   # a resumed or reused checkpoint may differ in these


def same_recipe(cfg: TrainConfig, stored: dict | None, ignore=NOT_RECIPE) -> bool:
    """Was `stored` (a checkpoint's or eval's train_config) made exactly as cfg would make it?"""
    mine = {k: v for k, v in asdict(cfg).items() if k not in ignore}
    return stored is not None and mine == {k: v for k, v in stored.items() if k not in ignore}


def train(cfg: TrainConfig, decomposer: Decomposer | None = None, resume: bool = False,
          stop_at: int | None = None, log=print) -> Path:
    """Train one policy; returns the checkpoint path. Works alone or under torchrun (DDP).

    resume: continue from cfg.out/checkpoint.pt (same flags required). stop_at: checkpoint and
    return at this step, as an interrupted run would (a long run can be done in slices)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    device = pick_device(cfg.device)
    if world > 1:  # torchrun: one process per device, gradients all-reduced by DDP
        import torch.distributed as dist
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
        if cfg.batch_size % world:
            raise ValueError(f"--batch-size {cfg.batch_size} must divide by {world} processes")
    say = log if rank == 0 else (lambda *a, **k: None)
    out = Path(cfg.out)
    ckpt_path = out / "checkpoint.pt"
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    if world > 1 and rank != 0:
        torch.distributed.barrier()            # rank 0 generates the demos first
    ds = prepare_dataset(cfg, decomposer or RuleDecomposer(), log=say)
    if world > 1 and rank == 0:
        torch.distributed.barrier()

    tokenizer = Tokenizer.build(ds.instructions)
    instr_tokens = tokenizer.encode(ds.instructions)                       # (n_instr, L)
    pcfg = cfg.policy_config(len(tokenizer), max(24, instr_tokens.shape[1]))
    set_seed(cfg.seed)
    model = VLAPolicy(pcfg).to(device)
    ema = [p.detach().clone() for p in model.parameters()] if cfg.ema else None
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    if resume and ckpt_path.exists():
        ck = load_checkpoint(ckpt_path)
        if not same_recipe(cfg, ck["train_config"], NOT_WEIGHTS):
            changed = [k for k, v in asdict(cfg).items() if ck["train_config"].get(k) != v
                       and k not in NOT_WEIGHTS]
            raise ValueError(f"--resume: {ckpt_path} was trained with other settings "
                             f"({', '.join(changed)}); resume with the same flags")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        if ema is not None:
            for e, v in zip(ema, ck["ema"]):
                e.copy_(v)
        start = ck["step"]
        say(f"resumed {ckpt_path} at step {start}")
    net = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel
        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    per_rank = cfg.batch_size // world
    sampler = MixedSampler(ds.full_ids, ds.sub_ids, per_rank, cfg.sub_ratio,
                           np.random.default_rng([cfg.seed, rank]))
    for _ in range(start):                     # replay the index stream: exact resume, ~us/step
        sampler.next_batch()
    noise = torch.Generator(device=device)

    def checkpoint(step):
        if rank != 0:
            return
        save_checkpoint(ckpt_path, step=step, model=model.state_dict(),
                        ema=[e.cpu() for e in ema] if ema else [], optimizer=opt.state_dict(),
                        train_config=asdict(cfg), policy_config=asdict(pcfg),
                        vocab=tokenizer.to_list(), norm=ds.stats,
                        params=sum(p.numel() for p in model.parameters()))

    say(f"training {sum(p.numel() for p in model.parameters()) / 1e6:.2f}M parameters on "
        f"{device}{f' x {world}' if world > 1 else ''}: {cfg.steps} steps, batch {cfg.batch_size}, "
        f"sub-task ratio {cfg.sub_ratio}, wrist mask "
        f"{f'on (p = {cfg.mask_prob})' if cfg.mask else 'off'}")
    t_log, losses = time.time(), []           # rate and ETA over the last log interval
    logf = open(out / "train_log.jsonl", "a") if rank == 0 else None
    model.train()
    for step in range(start, min(cfg.steps, stop_at or cfg.steps)):
        noise.manual_seed(cfg.seed * 1_000_003 + step * 7919 + rank)   # mask draw, tau, eps
        batch = model_batch(collate(ds, sampler.next_batch()), instr_tokens, cfg, noise, device)
        for group in opt.param_groups:
            group["lr"] = lr_at(step, cfg)
        loss = net(batch, noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        if ema is not None:
            with torch.no_grad():                 # ema <- ema + (1 - decay) * (p - ema)
                for e, p in zip(ema, model.parameters()):
                    e.lerp_(p, 1 - cfg.ema)
        losses.append(loss.item())
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.steps:
            rate = len(losses) / (time.time() - t_log)
            eta = (cfg.steps - done) / rate
            say(f"step {done:6d}/{cfg.steps}  loss {np.mean(losses):.4f}  "
                f"{rate:.1f} steps/s ({rate * cfg.batch_size:.0f} samples/s)  ETA {eta // 60:.0f}m{eta % 60:02.0f}s")
            if logf:
                logf.write(json.dumps({"step": done, "loss": float(np.mean(losses)),
                                       "lr": lr_at(step, cfg), "steps_per_s": rate}) + "\n")
                logf.flush()
            t_log, losses = time.time(), []
        if done % cfg.ckpt_every == 0 or done in (cfg.steps, stop_at):
            checkpoint(done)
    if logf:
        logf.close()
    if world > 1:
        torch.distributed.destroy_process_group()
    return ckpt_path


# ---- Evaluation (paper Table 1 layout) ----
class Policy:
    """A trained policy for rollouts: observation dicts + an instruction -> one action a step.

    Chunks of H actions are predicted with K Euler steps (eq. 4) and the first exec_steps are
    executed open-loop before re-planning. The wrist view is never masked at inference unless
    mask_at_inference; `views` blanks a camera (black frames) for the view ablation (Table 3).
    act() serves one episode (a robot); act_batch() steps parallel episodes with one forward pass.
    Each episode draws its flow noise from its own generator, seeded by (seed, episode seed), so
    an episode's actions do not depend on which episodes share its batch or ran before it.
    """

    def __init__(self, ck: dict, device="cpu", use_ema: bool = True, exec_steps: int | None = None,
                 mask_at_inference: bool = False, views: str = "both", seed: int = 0):
        if views not in VIEWS:
            raise ValueError(f"--views {views!r}: choose from {', '.join(VIEWS)}")
        self.device = torch.device(device)
        self.cfg = PolicyConfig(**ck["policy_config"])
        self.model = VLAPolicy(self.cfg)
        try:
            self.model.load_state_dict(ck["model"])
        except RuntimeError as e:
            raise ValueError(f"checkpoint weights do not fit its own config ({e}); the file "
                             f"was written by another version of acvla.py") from None
        if use_ema and ck.get("ema"):
            with torch.no_grad():
                for p, e in zip(self.model.parameters(), ck["ema"]):
                    p.copy_(e)
        self.model.to(self.device).eval()
        self.tokenizer = Tokenizer.from_list(ck["vocab"])
        self.stats = ck["norm"]
        self.image_size = self.cfg.image_size
        self.exec_steps = exec_steps or ck["train_config"]["exec_steps"]
        if not 1 <= self.exec_steps <= self.cfg.horizon:
            raise ValueError(f"--exec-steps {self.exec_steps}: between 1 and the horizon "
                             f"{self.cfg.horizon}")
        self.proprio = ck["train_config"].get("proprio", "full")
        self.mask_at_inference, self.views = mask_at_inference, views
        self.seed = seed
        self.queues: list[list[np.ndarray]] = []            # per episode: actions still to execute
        self.noise: list[torch.Generator] = []               # per episode: its flow-noise generator
        self.attention_log: list[dict] | None = None
        """set to a list to record, per place-phase chunk, the attention per token of each group"""

    def reset(self, n: int = 1, episode_seeds: list[int] | None = None) -> None:
        """Start n episodes (episode seeds 0..n-1 unless given): empty queues, fresh noise."""
        episode_seeds = list(range(n)) if episode_seeds is None else list(episode_seeds)
        self.queues = [[] for _ in episode_seeds]
        self.noise = [torch.Generator().manual_seed(int(np.random.SeedSequence(
            [self.seed, s]).generate_state(1)[0])) for s in episode_seeds]

    def keep(self, rows: list[int]) -> None:
        """Go on with these episodes only (by position), e.g. once the others are done."""
        self.queues = [self.queues[i] for i in rows]
        self.noise = [self.noise[i] for i in rows]

    def _images(self, obs: list[dict], key: str) -> torch.Tensor:
        x = torch.from_numpy(np.stack([o[key] for o in obs]))                # (B, S, S, 3)
        if self.views == f"no_{key}":
            x = torch.zeros_like(x)
        return x.to(self.device)

    def predict_chunks(self, obs: list[dict], instructions: list[str],
                       noise: torch.Tensor | None = None) -> np.ndarray:
        """-> (B, H, 7) actions in robot units (delta m, delta rad, gripper -1/+1).
        noise (B, H, 7): the flow's starting point x_0 (eq. 4); when None, drawn from `seed`
        alone (the same x_0 at every call; act_batch passes each episode's own draws)."""
        if noise is None:
            noise = torch.randn(len(obs), self.cfg.horizon, self.cfg.action_dim,
                                generator=torch.Generator().manual_seed(self.seed))
        state = np.stack([np.concatenate([o["ee_pose"], [o["gripper"]]]) for o in obs])
        state = torch.from_numpy(normalise(state, self.stats, "state")).to(self.device)
        state = policy_state(state, self.proprio)                            # (B, 7)
        tokens = self.tokenizer.encode(instructions).to(self.device)         # (B, L)
        mask = torch.full((len(obs),), self.mask_at_inference, device=self.device)
        attn = [] if self.attention_log is not None else None
        a = self.model.sample_actions(self._images(obs, "third"), self._images(obs, "wrist"),
                                      state, tokens, mask, noise=noise.to(self.device),
                                      attn_out=attn)  # (B, H, 7)
        if attn:
            self._log_attention(torch.stack(attn).mean(0), tokens.shape[1], obs)
        a = unnormalise(a.float().cpu().numpy(), self.stats, "action")
        a[..., GRIPPER_DIM] = np.where(a[..., GRIPPER_DIM] > 0, 1.0, -1.0)
        return a

    def _log_attention(self, w: torch.Tensor, num_words: int, obs: list[dict]) -> None:
        """w (B, Np+H) head attention per key -> attention_log, for samples whose fingers are
        closed (the place phase, by the mask's state condition). Per token of a group = the
        group's mass / its attendable keys (a masked key gets exactly 0)."""
        closed = AlignConfig.opening_threshold
        for i, o in enumerate(obs):
            if o["gripper"] < closed:
                self.attention_log.append({
                    g: float(w[i, sl].sum() / max(int((w[i, sl] > 0).sum()), 1))
                    for g, sl in self.model.token_groups(num_words).items()})

    def act_batch(self, obs: list[dict], instructions: list[str]) -> np.ndarray:
        """One action per parallel episode, (B, 7); re-plans those whose queue ran out."""
        if len(self.queues) != len(obs):
            self.reset(len(obs))
        empty = [i for i, q in enumerate(self.queues) if not q]
        if empty:
            shape = (self.cfg.horizon, self.cfg.action_dim)
            noise = torch.stack([torch.randn(shape, generator=self.noise[i]) for i in empty])
            chunks = self.predict_chunks([obs[i] for i in empty], [instructions[i] for i in empty],
                                         noise)
            for i, c in zip(empty, chunks):
                self.queues[i] = list(c[:self.exec_steps])
        return np.stack([q.pop(0) for q in self.queues])

    def act(self, obs: dict, instruction: str) -> np.ndarray:
        """One observation dict (sim_tasks.observation_spec) -> one action (7,), e.g. on a robot."""
        return self.act_batch([obs], [instruction])[0]


VIEWS = ("both", "no_third", "no_wrist")


def load_policy(path: str | Path, device: str = "cpu", **kw) -> Policy:
    """A checkpoint -> Policy (used by evaluation and by piper.py on a real arm)."""
    return Policy(load_checkpoint(path), device=device, **kw)


def chance_level(suite: str) -> float:
    """Success of a competent but ungrounded policy: a random object to a random receptacle
    (for two-object tasks, a random pair of objects), for the suite's scene."""
    import sim_tasks
    task = sim_tasks.TASKS[suite][0]
    items = sim_tasks.SCENES[task.scene]
    n_obj = sum(it.kind == "object" for it in items)
    n_rec = sum(it.kind == "receptacle" for it in items)
    k = len(task.steps)
    return 1.0 / (math.comb(n_obj, k) * n_rec ** k)


def rollout(policy: Policy, task_id: str, seeds: list[int], image_size: int,
            parallel: int = 10, place_instruction: str | None = None,
            swap_after: int = 10) -> list[tuple[str, int]]:
    """One episode per seed -> TaskEnv.outcome(): ('success' / 'no grasp' / ..., index of the
    first unfinished pick-and-place). `parallel` episodes are stepped in lockstep, each with its
    own env and action queue, so the policy runs batched (one forward pass for all of them).
    With place_instruction, an episode is told it instead of the task's instruction from the
    moment its fingers have been closed for swap_after steps (the instruction swap, swap_test)."""
    import sim_tasks
    envs = [sim_tasks.TaskEnv(task_id, image_size) for _ in range(min(parallel, len(seeds)))]
    closed_below = AlignConfig.opening_threshold
    results = []
    for g in range(0, len(seeds), len(envs)):
        group = list(zip(envs, seeds[g:g + len(envs)]))
        obs = [env.reset(s) for env, s in group]
        live = list(range(len(group)))
        policy.reset(len(group), episode_seeds=[s for _, s in group])
        instr = group[0][0].task.instruction
        closed_for = [0] * len(group)               # steps with closed fingers; latched once swapped
        while live:
            told = [place_instruction if place_instruction and closed_for[i] >= swap_after
                    else instr for i in live]
            actions = policy.act_batch([obs[i] for i in live], told)
            going = []                               # positions in `live` of unfinished episodes
            for pos, (i, a) in enumerate(zip(live, actions)):
                obs[i], _, done = group[i][0].step(a)
                held = closed_for[i] >= swap_after or obs[i]["gripper"] < closed_below
                closed_for[i] = closed_for[i] + 1 if held else 0
                if not done:
                    going.append(pos)
            live = [live[p] for p in going]
            policy.keep(going)
        results += [env.outcome() for env, _ in group]
    for env in envs:
        env.close()
    return results


def eval_episode_seeds(task, episodes: int, seed: int = 0) -> list[int]:
    """Episode seeds of one task under evaluation seed `seed`; never a demo seed (< 10^7)."""
    return [10_000_000 + 100_000 * seed + 1000 * task.index + i for i in range(episodes)]


def evaluate(policy: Policy, suites=None, episodes: int = 10, seeds=(0,), log=print) -> dict:
    """Success rates in the paper's Table 1 layout; every task gets `episodes` per seed."""
    import sim_tasks
    suites = suites or sim_tasks.SUITES
    res = {"episodes_per_seed": episodes, "seeds": list(seeds), "views": policy.views,
           "mask_at_inference": policy.mask_at_inference, "exec_steps": policy.exec_steps,
           "suites": {}}
    t0, n_done = time.time(), 0
    n_total = sum(len(sim_tasks.TASKS[s]) for s in suites) * episodes * len(seeds)
    for suite in suites:
        per_seed, per_task, failures = [], {}, {}
        for seed in seeds:
            wins = []
            for task in sim_tasks.TASKS[suite]:
                outcomes = rollout(policy, task.id, eval_episode_seeds(task, episodes, seed),
                                   policy.image_size)
                for o, k in outcomes:    # e.g. "no grasp", or "no grasp #2" in a two-object task
                    if o != "success":
                        why = o if k == 0 else f"{o} #{k + 1}"
                        failures[why] = failures.get(why, 0) + 1
                ok = [o == "success" for o, _ in outcomes]
                per_task.setdefault(task.id, []).extend(ok)
                wins += ok
                n_done += len(ok)
            per_seed.append(float(np.mean(wins)))
        rate = float(np.mean(per_seed))
        res["suites"][suite] = {"success": rate, "per_seed": per_seed, "chance": chance_level(suite),
                                "per_task": {k: float(np.mean(v)) for k, v in per_task.items()},
                                "failures": failures}
        el = time.time() - t0
        why = ", ".join(f"{k} {v}" for k, v in res["suites"][suite]["failures"].items())
        log(f"  {suite:12s} {100 * rate:5.1f}%  (chance {100 * chance_level(suite):.0f}%)   "
            f"[{n_done}/{n_total} episodes, {el:.0f}s, ETA {el / n_done * (n_total - n_done):.0f}s]"
            + (f"  failures: {why}" if why else ""))
    s = res["suites"]
    ind = [s[k]["success"] for k in sim_tasks.TRAIN_SUITES if k in s]
    ood = [s[k]["success"] for k in sim_tasks.OOD_SUITES if k in s]
    res["in_d"] = float(np.mean(ind)) if ind else None
    res["ood"] = float(np.mean(ood)) if ood else None
    res["avg"] = float(np.mean(ind + ood))
    return res


TABLE_COLUMNS = (("spatial", "Spatial"), ("goal", "Goal"), ("object", "Object"), ("long", "Long"),
                 ("spatial_ood", "Spatial-OOD"), ("goal_ood", "Goal-OOD"))


def format_table(results: dict[str, dict]) -> str:
    """{row name: evaluate() result} -> the paper's Table 1 layout, success in %."""
    head = "| Model | " + " | ".join(c for _, c in TABLE_COLUMNS) + " | AVG |"
    lines = [head, "|" + "---|" * (len(TABLE_COLUMNS) + 2)]
    for name, r in results.items():
        cells = [f"{100 * r['suites'][k]['success']:.1f}" if k in r["suites"] else "-"
                 for k, _ in TABLE_COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {100 * r['avg']:.1f} |")
    chance = next(iter(results.values()))["suites"]
    lines.append("| chance | " + " | ".join(f"{100 * chance[k]['chance']:.1f}" if k in chance else "-"
                                            for k, _ in TABLE_COLUMNS) + " | |")
    return "\n".join(lines)


# ---- Ablation: paper Table 2 (recipe rows), Table 3 (camera views), Figure 5 (attention) ----
# Every row trains from the same demos for the same steps with the same seeds and is evaluated on
# the same episodes; only the recipe differs. Finished rows are found on disk and reused, so a run
# that stops (or is stopped) picks up where it was, and --rows / --seeds add work to a table.
ABLATION_ROWS = {      # Table 2: row -> (TrainConfig overrides); raw / sub = which samples
    "raw": dict(sub_ratio=0.0, mask=False),
    "sub": dict(sub_ratio=1.0, mask=False),
    "raw+sub": dict(sub_ratio=0.5, mask=False),
    "raw+mask": dict(sub_ratio=0.0, mask=True),
    "raw+sub+mask": dict(sub_ratio=0.5, mask=True),
}
T_975 = (12.71, 4.30, 3.18, 2.78, 2.57, 2.45, 2.36, 2.31, 2.26)  # Student t quantiles, df 1..9


def interval95(per_seed: list[float], episodes: int) -> tuple[float, float]:
    """95% interval of a success rate. Several seeds: Student t over the seed means (seed-to-seed
    spread is the larger noise). One seed: Wilson score interval over its `episodes` trials."""
    n = len(per_seed)
    m = float(np.mean(per_seed))
    if n >= 2:
        t = T_975[n - 2] if n - 2 < len(T_975) else 1.96
        half = t * float(np.std(per_seed, ddof=1)) / n ** 0.5  # a float: results go to JSON
        return max(0.0, m - half), min(1.0, m + half)
    z2 = 1.96 ** 2
    centre = (m + z2 / (2 * episodes)) / (1 + z2 / episodes)
    half = 1.96 * math.sqrt(m * (1 - m) / episodes + z2 / (4 * episodes ** 2)) / (1 + z2 / episodes)
    return max(0.0, centre - half), min(1.0, centre + half)


def write_json_atomic(path: Path, obj) -> None:
    """A crash mid-write leaves the old file, never half of a new one."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def finished_checkpoint(cfg: TrainConfig) -> Path | None:
    """cfg.out/checkpoint.pt if it holds a finished run of this recipe, else None."""
    path = Path(cfg.out) / "checkpoint.pt"
    if not path.exists():
        return None
    ck = load_checkpoint(path)
    same = same_recipe(cfg, ck["train_config"], NOT_WEIGHTS)
    return path if ck["step"] >= cfg.steps and same else None


def cached_eval(path: Path, cfg: TrainConfig, episodes: int, views: str, suites) -> dict | None:
    """A stored evaluate() result if it was made from this config, model format, views and
    episode budget."""
    if not path.exists():
        return None
    res = json.loads(path.read_text())
    same = (same_recipe(cfg, res.get("train_config")) and res.get("format") == CKPT_FORMAT
            and res.get("episodes_per_seed") == episodes
            and res.get("views") == views and sorted(res["suites"]) == sorted(suites))
    return res if same else None


def trained_and_evaluated(cfg: TrainConfig, episodes: int, views: str = "both", suites=None,
                          log=print) -> dict:
    """Train cfg (resuming a partial run, reusing a finished one), then evaluate it once on
    evaluation seed 0 for every row, so rows are compared on identical episodes."""
    import sim_tasks
    suites = tuple(suites or sim_tasks.SUITES)
    path = Path(cfg.out) / f"eval_{views}.json"
    res = cached_eval(path, cfg, episodes, views, suites)
    if res is not None:
        log(f"{cfg.out}: reusing {path.name}")
        return res
    ckpt = finished_checkpoint(cfg) or train(cfg, resume=True, log=log)
    log(f"evaluating {ckpt} ({views}, {episodes} episodes per task) ...")
    policy = load_policy(ckpt, pick_device(cfg.device), views=views, exec_steps=cfg.exec_steps)
    res = evaluate(policy, suites, episodes, seeds=(0,), log=log)
    res["train_config"], res["format"] = asdict(cfg), CKPT_FORMAT
    write_json_atomic(path, res)
    return res


def ablation_config(base: TrainConfig, row: str, seed: int, root: Path) -> TrainConfig:
    return replace(base, **ABLATION_ROWS[row], seed=seed, out=str(root / row / f"seed{seed}"))


def summarise_row(per_seed: list[dict]) -> dict:
    """evaluate() results of one row, one per seed -> means, per-seed values, 95% intervals."""
    import sim_tasks
    out = {}
    for key, suites in (("in_d", sim_tasks.TRAIN_SUITES), ("spatial_ood", ("spatial_ood",)),
                        ("goal_ood", ("goal_ood",)), ("ood", sim_tasks.OOD_SUITES)):
        vals = [float(np.mean([r["suites"][s]["success"] for s in suites])) for r in per_seed]
        n = per_seed[0]["episodes_per_seed"] * sum(len(sim_tasks.TASKS[s]) for s in suites)
        out[key] = {"mean": float(np.mean(vals)), "per_seed": vals, "ci95": interval95(vals, n)}
    return out


def ablation_claims(rows: dict[str, dict]) -> list[tuple[str, bool, str]]:
    """The paper's Table 2 claims, checked on the measured rows: (claim, holds, the numbers)."""
    def m(row, key):
        return 100 * rows[row][key]["mean"]

    claims = []
    if {"raw", "raw+sub+mask"} <= rows.keys():
        gain = m("raw+sub+mask", "ood") - m("raw", "ood")
        claims.append(("raw+sub+mask beats raw on OOD by >= 20 points", gain >= 20,
                       f"{m('raw+sub+mask', 'ood'):.1f} vs {m('raw', 'ood'):.1f} ({gain:+.1f})"))
        d_ind = m("raw+sub+mask", "in_d") - m("raw", "in_d")
        claims.append(("raw+sub+mask loses at most 3 In-D points to raw", d_ind >= -3,
                       f"{m('raw+sub+mask', 'in_d'):.1f} vs {m('raw', 'in_d'):.1f} ({d_ind:+.1f})"))
        lo_best, hi_raw = rows["raw+sub+mask"]["ood"]["ci95"][0], rows["raw"]["ood"]["ci95"][1]
        claims.append(("their OOD 95% intervals are apart", lo_best > hi_raw,
                       f"lower {100 * lo_best:.1f} vs upper {100 * hi_raw:.1f}"))
    for a, b in (("raw", "raw+mask"), ("raw", "raw+sub"), ("raw+sub", "raw+sub+mask")):
        if {a, b} <= rows.keys():
            claims.append((f"OOD: {a} < {b}", m(a, "ood") < m(b, "ood"),
                           f"{m(a, 'ood'):.1f} vs {m(b, 'ood'):.1f}"))
    if {"raw", "sub"} <= rows.keys():
        drop = m("raw", "in_d") - m("sub", "in_d")
        claims.append(("sub-only collapses In-D (>= 10 points below raw)", drop >= 10,
                       f"{m('sub', 'in_d'):.1f} vs {m('raw', 'in_d'):.1f}"))
        claims.append(("OOD: raw < sub", m("raw", "ood") < m("sub", "ood"),
                       f"{m('raw', 'ood'):.1f} vs {m('sub', 'ood'):.1f}"))
    return claims


PROBE_GROUPS = ("wrist", "third", "text", "state")


def probe_attention(ckpts: list[str], suites, episodes: int = 5, device: str = "cpu",
                    exec_steps: int | None = None) -> dict:
    """Figure 5 (right): during the place phase (fingers closed, the mask's state condition)
    of rollouts, the attention weight each key token of a group receives from the action
    tokens, averaged over DiT layers, heads, action queries, K Euler steps, tokens of the group
    and place-phase chunks; averaged over the checkpoints (seeds) given."""
    import sim_tasks
    sums, chunks = dict.fromkeys(PROBE_GROUPS, 0.0), 0
    for ckpt in ckpts:
        policy = load_policy(ckpt, pick_device(device), exec_steps=exec_steps)
        policy.attention_log = []
        for suite in suites:
            for task in sim_tasks.TASKS[suite]:
                rollout(policy, task.id, [20_000_000 + 1000 * task.index + i for i in range(episodes)],
                        policy.image_size)
        for rec in policy.attention_log:
            chunks += 1
            for g in PROBE_GROUPS:
                sums[g] += rec[g]
    return {**{g: v / max(chunks, 1) for g, v in sums.items()}, "chunks": chunks}


def format_probe_row(name: str, p: dict) -> str:
    """One probe_attention() result -> a Markdown table row, weights x 100."""
    cells = " | ".join(f"{100 * p[g]:.2f}" for g in PROBE_GROUPS)
    return f"| {name} | {cells} | {p['chunks']} |"


def format_ablation(summary: dict) -> str:
    """ablate's summary -> Markdown: Table 2, its claims, Table 3, the Figure 5 probe."""
    def cell(s):
        lo, hi = s["ci95"]
        return f"{100 * s['mean']:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"

    def yes(b):
        return "x" if b else ""

    lines = ["Table 2 (success %, mean [95% interval]; seeds " + ", ".join(map(str, summary["seeds"]))
             + f"; {summary['episodes']} episodes per task and seed)", "",
             "| Row | Raw | Sub | Mask | In-D | Spatial-OOD | Goal-OOD | OOD mean | per seed In-D / OOD |",
             "|---|---|---|---|---|---|---|---|---|"]
    for row, s in summary["rows"].items():
        o = ABLATION_ROWS[row]
        per = "; ".join(f"{100 * i:.0f} / {100 * d:.0f}"
                        for i, d in zip(s["in_d"]["per_seed"], s["ood"]["per_seed"]))
        lines.append(f"| {row} | {yes(o['sub_ratio'] < 1)} | {yes(o['sub_ratio'] > 0)} | "
                     f"{yes(o['mask'])} | {cell(s['in_d'])} | {cell(s['spatial_ood'])} | "
                     f"{cell(s['goal_ood'])} | {cell(s['ood'])} | {per} |")
    if summary["claims"]:
        lines += ["", "Paper claims, as measured here:", ""]
        lines += [f"- [{'holds' if ok else 'does not hold'}] {c}: {nums}"
                  for c, ok, nums in summary["claims"]]
    if summary.get("views"):
        lines += ["", "Table 3 (camera views at inference, success %, mean over seeds)", "",
                  "| Row | Views | Spatial | Goal | Object | Long |", "|---|---|---|---|---|---|"]
        for row, by_view in summary["views"].items():
            for view, suites in by_view.items():
                lines.append(f"| {row} | {view} | " + " | ".join(
                    f"{100 * suites[k]:.1f}" for k in ("spatial", "goal", "object", "long")) + " |")
    if summary.get("probe"):
        lines += ["", "Figure 5 (right): mean attention weight per token of the action tokens, "
                  "place phase of OOD episodes (x 100)", "",
                  "| Row | wrist | third-person | text | state | place-phase chunks |",
                  "|---|---|---|---|---|---|"]
        lines += [format_probe_row(row, p) for row, p in summary["probe"].items()]
    return "\n".join(lines)


def ablate(base: TrainConfig, rows=tuple(ABLATION_ROWS), seeds=(0,), episodes: int = 10,
           view_rows=("raw",), probe_episodes: int = 5, root="runs/ablation",
           results="results", log=print) -> dict:
    """Train and evaluate every (row, seed) not already on disk, then the view ablation and the
    attention probe; write results/ablation.json and .md after every finished piece of work."""
    import sim_tasks
    unknown = [r for r in rows if r not in ABLATION_ROWS]
    if unknown:
        raise ValueError(f"--rows: unknown {', '.join(unknown)}; choose from {', '.join(ABLATION_ROWS)}")
    root, results = Path(root), Path(results)
    results.mkdir(parents=True, exist_ok=True)
    name = "ablation_tiny" if base.tiny else "ablation"
    summary = {"seeds": list(seeds), "episodes": episodes, "steps": base.steps,
               "demos": base.demos, "rows": {}, "views": {}, "probe": {}, "claims": []}
    t0 = time.time()

    def save():
        summary["wall_s"] = round(time.time() - t0)
        write_json_atomic(results / f"{name}.json", summary)
        (results / f"{name}.md").write_text(format_ablation(summary) + "\n")

    per_row: dict[str, list[dict]] = {}
    for i, (seed, row) in enumerate((s, r) for s in seeds for r in rows):
        log(f"== ablation {row}, seed {seed} [{i + 1}/{len(rows) * len(seeds)}, "
            f"{time.time() - t0:.0f}s so far]")
        per_row.setdefault(row, []).append(
            trained_and_evaluated(ablation_config(base, row, seed, root), episodes, log=log))
        summary["rows"] = {r: summarise_row(v) for r, v in per_row.items()}
        summary["claims"] = ablation_claims(summary["rows"])
        save()
    for row in [r for r in view_rows if r in rows]:
        by_view = {"both": per_row[row]}
        for view in ("no_third", "no_wrist"):
            by_view[view] = [trained_and_evaluated(ablation_config(base, row, s, root), episodes,
                                                   view, sim_tasks.TRAIN_SUITES, log=log)
                             for s in seeds]
        summary["views"][row] = {v: {k: float(np.mean([r["suites"][k]["success"] for r in rs]))
                                     for k in sim_tasks.TRAIN_SUITES} for v, rs in by_view.items()}
        save()
    if probe_episodes:
        for row in ("raw", "raw+sub+mask"):
            if row in rows:
                ckpts = [ablation_config(base, row, s, root).out + "/checkpoint.pt" for s in seeds]
                summary["probe"][row] = probe_attention(ckpts, sim_tasks.OOD_SUITES, probe_episodes,
                                                        base.device, base.exec_steps)
        save()
    log(format_ablation(summary))
    log(f"written to {results / name}.json and .md ({time.time() - t0:.0f}s)")
    return summary


# ---- Analysis: does the place follow the words? (the instruction swap) ----
def trained_place_instruction(task) -> str:
    """The instruction of the first training task of the same scene that places in this
    one-step task's receptacle: words the policy was trained to follow for this place."""
    import sim_tasks
    if len(task.steps) != 1:
        raise ValueError(f"{task.id}: the instruction swap needs a one pick-and-place task")
    receptacle = task.steps[0][1]
    for t in sim_tasks.all_tasks(sim_tasks.TRAIN_SUITES):
        if t.scene == task.scene and len(t.steps) == 1 and t.steps[0][1] == receptacle:
            return t.instruction
    raise ValueError(f"{task.id}: no training task of scene '{task.scene}' places in {receptacle}")


def swap_test(policy: Policy, suites=("spatial_ood", "goal_ood"), episodes: int = 10,
              swap_after: int = 10, log=print) -> dict:
    """Does the place follow the words? Every task is rolled out twice on the same episodes: told
    its own instruction throughout, and told the trained instruction for its receptacle from
    the moment the object is held. Success only when swapped means the motion is within reach
    and the instruction's words steer the place. -> {task id: outcome counts of both}."""
    import sim_tasks
    out = {}
    for task in sim_tasks.all_tasks(suites):
        seeds = eval_episode_seeds(task, episodes)
        swapped_in = trained_place_instruction(task)
        counts = {}
        for name, place in (("own", None), ("swapped", swapped_in)):
            outcomes = [o for o, _ in rollout(policy, task.id, seeds, policy.image_size,
                                              place_instruction=place, swap_after=swap_after)]
            counts[name] = {o: outcomes.count(o) for o in sorted(set(outcomes))}
        out[task.id] = {"instruction": task.instruction, "swapped_in": swapped_in, **counts}
        own, sw = (counts[k].get("success", 0) for k in ("own", "swapped"))
        log(f"  {task.id:14s} success {own}/{episodes} own, {sw}/{episodes} swapped   "
            f"own: {counts['own']}   swapped: {counts['swapped']}\n"
            f"  {'':14s} own \"{task.instruction}\" -> swapped in \"{swapped_in}\"")
    return out


# ---- CLI ----


def make_decomposer(args) -> Decomposer:
    """Rules by default; the LLM when --llm-url / ACVLA_LLM_URL is set; cached with --cache."""
    dec: Decomposer = RuleDecomposer()
    if args.llm_url or args.llm_model or os.environ.get("ACVLA_LLM_URL"):
        dec = LLMDecomposer(LLMConfig.from_env(args.llm_url, args.llm_model, args.llm_key,
                                               timeout_s=args.llm_timeout))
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
        label = str(cols[j])
        ruler[j:j + len(label)] = label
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


def cmd_decompose(args) -> int:
    dec = make_decomposer(args)
    if args.demos:
        import sim_tasks  # lazy: only this command reads demo folders
        demos = sim_tasks.load_demo_dir(args.demos)
        out = {}
        for d, subs in zip(demos, decompose_demos(demos, dec)):
            out[str(d["meta"].get("instruction"))] = subs
        print(json.dumps(out, indent=1))
        return 0
    if args.instruction is None:
        print("error: give an instruction or --demos DIR", file=sys.stderr)
        return 2
    try:
        print(json.dumps(dec.decompose(args.instruction)))
    except (TypeError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def cmd_align(args) -> int:
    import sim_tasks  # lazy: only this command reads demo folders
    cfg = AlignConfig(horizon=args.horizon, eps=args.eps, gripper=args.gripper,
                      opening_threshold=args.opening_threshold, min_run=args.min_run,
                      use_rpy=args.use_rpy)
    demos = sim_tasks.load_demo_dir(args.demos)
    if not demos:
        print(f"error: {args.demos} lists no demos", file=sys.stderr)
        return 2
    subtasks = decompose_demos(demos, make_decomposer(args))
    alignments, fit = align_demos(demos, subtasks, cfg)
    print(f"{len(demos)} demos from {args.demos}; H = {cfg.horizon}, gripper = {cfg.gripper}, "
          f"debounce {cfg.min_run} steps")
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
    agree = sum(subtasks[i] == d["meta"].get("subtasks") for i, d in enumerate(demos)
                if "subtasks" in d["meta"])
    n_gt = sum("subtasks" in d["meta"] for d in demos)
    if n_gt:
        print(f"decomposer matches meta['subtasks'] on {agree} / {n_gt} demos")
    show = args.show if args.show is not None else (ok[0] if ok else 0)
    show = min(max(show, 0), len(demos) - 1)
    al = alignments[show]
    print(f"\ndemo {show}: {demos[show]['meta'].get('instruction')!r}, T = "
          f"{len(demos[show]['actions'])}" + (f"  LEFT OUT: {al.reason}" if not al.ok else ""))
    for s in al.segments:
        print(f"  [{s.start:4d}, {s.end:4d})  {s.phase:<6} {s.instruction}")
    has_truth = [i for i, d in enumerate(demos)
                 if len(d["subtask"]) and np.asarray(d["subtask"]).min() >= 0]
    print(timeline(al, fit.eps, demos[show]["subtask"] if show in has_truth else None))
    if has_truth:
        errs, mismatched, n_true, n_missed = [], 0, 0, 0
        for i in has_truth:
            truth = np.asarray(demos[i]["subtask"])
            nb = int((truth[1:] != truth[:-1]).sum())
            n_true += nb
            e = boundary_errors(alignments[i].segments, truth) if alignments[i].ok else None
            if e is None:
                mismatched += alignments[i].ok
                n_missed += nb
            else:
                errs.append(e)
        e = np.concatenate(errs) if errs else np.zeros(0)
        within = int((e <= 2).sum())
        print(f"\nscore against the simulator's sub-task labels ({len(has_truth)} demos):")
        if len(e):
            print(f"  mean boundary error {e.mean():.2f} steps, max {int(e.max())}; within +-2 "
                  f"steps: {within} / {len(e)} = {100 * within / len(e):.1f}% of the aligned "
                  f"demos' boundaries (target >= 95%)")
        print(f"  counting left-out and miscounted demos as misses: {within} / {n_true} = "
              f"{100 * within / max(n_true, 1):.1f}% ({mismatched} aligned demo(s) with another "
              f"sub-task count than the labels)")
    return 0


def field_docs(cls) -> dict[str, str]:
    """The docstring under each dataclass field, for --help (one place to document a flag)."""
    src = inspect.getsource(cls)
    return dict(re.findall(r"^    (\w+): [^\n]*\n    \"\"\"(.+?)\"\"\"", src, re.M))


def train_config_from_args(args) -> TrainConfig:
    """Flags -> TrainConfig: --tiny picks the tiny defaults, explicit flags override either."""
    given = {f.name: getattr(args, f.name) for f in fields(TrainConfig)
             if getattr(args, f.name, None) is not None}
    return tiny_train_config(**given) if args.tiny else TrainConfig(**given)


def print_results(name: str, res: dict, path: Path) -> None:
    write_json_atomic(path, res)
    print(format_table({name: res}))
    means = "".join(f", {k} {100 * res[k]:.1f}" for k in ("in_d", "ood") if res[k] is not None)
    print(f"(success %, {res['episodes_per_seed']} episodes per task x {len(res['seeds'])} "
          f"seed(s){means}; written to {path})")


def cmd_train(args) -> int:
    cfg = train_config_from_args(args)
    t0 = time.time()
    ckpt = train(cfg, make_decomposer(args), resume=args.resume)
    if int(os.environ.get("RANK", "0")) != 0 or args.eval_episodes == 0:
        return 0
    episodes = args.eval_episodes or (2 if cfg.tiny else 10)
    print(f"evaluating {ckpt} ({episodes} episodes per task) ...")
    res = evaluate(load_policy(ckpt, pick_device(cfg.device)), episodes=episodes)
    print_results(Path(cfg.out).name, res, Path(cfg.out) / "eval.json")
    print(f"total {time.time() - t0:.0f}s")
    return 0


def cmd_eval(args) -> int:
    import sim_tasks
    policy = load_policy(args.ckpt, pick_device(args.device), mask_at_inference=args.mask_at_inference,
                         views=args.views, use_ema=not args.no_ema, exec_steps=args.exec_steps)
    seeds = [int(s) for s in args.seeds.split(",")]
    res = evaluate(policy, sim_tasks.parse_suites(args.suites), args.episodes, seeds)
    res["ckpt"] = str(args.ckpt)
    out = Path(args.out) if args.out else Path(args.ckpt).with_name(f"eval_{args.views}.json")
    print_results(Path(args.ckpt).parent.name, res, out)
    return 0


def cmd_ablate(args) -> int:
    given = {k: v for k, v in (("steps", args.steps), ("demos", args.demos),
                               ("device", args.device)) if v is not None}
    base = tiny_train_config(**given) if args.tiny else TrainConfig(**given)
    root = args.root or ("runs/ablation_tiny" if args.tiny else "runs/ablation")
    episodes = args.eval_episodes or (2 if args.tiny else 10)
    ablate(base, [r.strip() for r in args.rows.split(",")], [int(x) for x in args.seeds.split(",")],
           episodes, [r for r in args.view_rows.split(",") if r], args.probe_episodes, root,
           args.results or (root if args.tiny else "results"))
    return 0


def cmd_probe(args) -> int:
    import sim_tasks
    print(f"attention per token of the action tokens, place phase, suites {args.suites} (x 100)")
    print("| Checkpoint | " + " | ".join(PROBE_GROUPS) + " | place-phase chunks |")
    print("|---|" + "---|" * (len(PROBE_GROUPS) + 1))
    for ckpt in args.ckpt:
        p = probe_attention([ckpt], sim_tasks.parse_suites(args.suites), args.episodes, args.device)
        print(format_probe_row(ckpt, p))
    return 0


def cmd_swap(args) -> int:
    import sim_tasks
    if args.after < 1:
        raise ValueError(f"--after {args.after}: must be >= 1 step")
    policy = load_policy(args.ckpt, pick_device(args.device), exec_steps=args.exec_steps)
    print(f"instruction swap after {args.after} closed steps, {args.episodes} episodes per task")
    res = swap_test(policy, sim_tasks.parse_suites(args.suites), args.episodes, args.after)
    if args.out:
        write_json_atomic(Path(args.out), {"ckpt": str(args.ckpt), "episodes": args.episodes,
                                           "swap_after": args.after, "tasks": res})
    return 0


def cmd_bench(args) -> int:
    torch.set_num_threads(args.threads or torch.get_num_threads())
    import sim_tasks
    vocab = len(Tokenizer.build([t.instruction for t in sim_tasks.all_tasks()]))
    cfg = (tiny_train_config() if args.tiny else TrainConfig()).policy_config(vocab, 24)
    r = bench_model(cfg, batch=args.batch_size)
    print(f"{'tiny' if args.tiny else 'default'} model, {r['params'] / 1e6:.2f}M parameters, "
          f"{torch.get_num_threads()} threads:")
    print(f"  inference: {r['ms_per_chunk']:.1f} ms per action chunk (H={cfg.horizon}, "
          f"K={cfg.num_euler_steps} Euler steps, batch 1)")
    print(f"  training: {r['train_samples_per_s']:.0f} samples/s at batch {args.batch_size}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="acvla.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    def llm_flags(q):
        q.add_argument("--llm-url", default=None, help="OpenAI-compatible base URL, e.g. "
                       "http://127.0.0.1:8000/v1 (env ACVLA_LLM_URL); default: rule-based")
        q.add_argument("--llm-model", default=None, help="model name (env ACVLA_LLM_MODEL)")
        q.add_argument("--llm-key", default=None, help="API key (env ACVLA_LLM_API_KEY or "
                       "OPENAI_API_KEY; prefer the environment, flags show in `ps`)")
        q.add_argument("--llm-timeout", type=float, default=30.0, help="seconds per attempt")
        q.add_argument("--cache", default=None, help="JSON file of decompositions, read and "
                       "extended, so a dataset is decomposed once")

    q = sub.add_parser("decompose", help="print an instruction's sub-tasks as a JSON array")
    q.add_argument("instruction", nargs="?", default=None)
    q.add_argument("--demos", default=None, help="decompose every instruction of a demo folder")
    llm_flags(q)
    q.set_defaults(func=cmd_decompose)

    q = sub.add_parser("align", help="cut demos into sub-task segments (eq. 2) and report")
    q.add_argument("--demos", required=True, help="folder written by `python sim_tasks.py demos`")
    q.add_argument("--horizon", type=int, default=AlignConfig.horizon, help="H of eq. 2")
    q.add_argument("--eps", type=float, default=None, help="m/step; default: fit by two-means")
    q.add_argument("--gripper", choices=("command", "opening"), default="command")
    q.add_argument("--opening-threshold", type=float, default=AlignConfig.opening_threshold)
    q.add_argument("--min-run", type=int, default=AlignConfig.min_run, help="debounce, steps")
    q.add_argument("--use-rpy", action="store_true", help="include rpy in the displacement")
    q.add_argument("--show", type=int, default=None, help="demo index for the timeline")
    llm_flags(q)
    q.set_defaults(func=cmd_align)

    train_help = field_docs(TrainConfig)
    q = sub.add_parser("train", help="train a policy (demos generated on first use), then evaluate")
    q.add_argument("--tiny", action="store_true", help="the tiny everything: a 2-minute CPU run")
    for f in fields(TrainConfig):
        if f.name in ("tiny", "mask"):
            continue
        flag = "--" + f.name.replace("_", "-")
        q.add_argument(flag, type=type(f.default), default=None,
                       help=f"{train_help.get(f.name, '')} (default {f.default})")
    q.add_argument("--mask", action=argparse.BooleanOptionalAction, default=None,
                   help="wrist mask on 'place' samples (sec. 3.3); --no-mask for the raw recipe")
    q.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt exactly")
    q.add_argument("--eval-episodes", type=int, default=None,
                   help="episodes per task after training (default 10, tiny 2; 0 = skip)")
    llm_flags(q)
    q.set_defaults(func=cmd_train)

    q = sub.add_parser("eval", help="roll a checkpoint out in the simulator suites (Table 1)")
    q.add_argument("--ckpt", required=True)
    q.add_argument("--episodes", type=int, default=10, help="per task and seed")
    q.add_argument("--seeds", default="0", help="comma list of evaluation seeds")
    q.add_argument("--suites", default="all", help="comma list, or all / train / ood")
    q.add_argument("--views", default="both", choices=VIEWS, help="blank a camera (Table 3)")
    q.add_argument("--mask-at-inference", action="store_true", help="hide the wrist view always")
    q.add_argument("--no-ema", action="store_true", help="raw weights instead of the EMA")
    q.add_argument("--exec-steps", type=int, default=None,
                   help="actions executed per chunk before re-planning (default: as trained)")
    q.add_argument("--device", default="auto")
    q.add_argument("--out", default=None, help="JSON path (default next to the checkpoint)")
    q.set_defaults(func=cmd_eval)

    q = sub.add_parser("ablate", help="paper Tables 2-3 and Figure 5: train and evaluate every "
                       "recipe row with the same data, steps and episodes (resumable)")
    q.add_argument("--tiny", action="store_true", help="tiny rows, a smoke run of the whole table")
    q.add_argument("--rows", default=",".join(ABLATION_ROWS), help="comma list of rows")
    q.add_argument("--seeds", default="0", help="comma list of training seeds")
    q.add_argument("--eval-episodes", "--episodes", type=int, default=None,
                   help="episodes per task and seed (default 10, tiny 2)")
    q.add_argument("--steps", type=int, default=None, help="training steps of every row")
    q.add_argument("--demos", default=None, help="demo folder shared by every row")
    q.add_argument("--view-rows", default="raw", help="rows also evaluated without each camera "
                   "(Table 3); empty for none")
    q.add_argument("--probe-episodes", type=int, default=5,
                   help="OOD episodes per task for the attention probe; 0 = skip")
    q.add_argument("--root", default=None, help="run folders (default runs/ablation[_tiny])")
    q.add_argument("--results", default=None, help="where ablation.json/.md go (default results/)")
    q.add_argument("--device", default=None)
    q.set_defaults(func=cmd_ablate)

    q = sub.add_parser("probe", help="attention per token on wrist / third-person / text "
                       "during the place phase (paper Figure 5, right)")
    q.add_argument("--ckpt", action="append", required=True, help="repeat to compare checkpoints")
    q.add_argument("--suites", default="ood", help="comma list, or all / train / ood")
    q.add_argument("--episodes", type=int, default=5, help="per task")
    q.add_argument("--device", default="cpu")
    q.set_defaults(func=cmd_probe)

    q = sub.add_parser("swap", help="does the place follow the words? OOD rollouts told, once "
                       "the object is held, the trained instruction for their receptacle")
    q.add_argument("--ckpt", required=True)
    q.add_argument("--suites", default="ood", help="comma list of one-object suites, or ood")
    q.add_argument("--episodes", type=int, default=10, help="per task")
    q.add_argument("--after", type=int, default=10, help="swap once the fingers have been closed "
                   "this many steps (so the grasp has settled)")
    q.add_argument("--exec-steps", type=int, default=None, help="actions run per chunk")
    q.add_argument("--out", default=None, help="write the outcome counts as JSON")
    q.add_argument("--device", default="cpu")
    q.set_defaults(func=cmd_swap)

    q = sub.add_parser("bench", help="ms per action chunk and training samples/s")
    q.add_argument("--tiny", action="store_true")
    q.add_argument("--batch-size", type=int, default=32)
    q.add_argument("--threads", type=int, default=None)
    q.set_defaults(func=cmd_bench)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    warnings.formatwarning = lambda msg, cat, *a, **k: f"warning: {msg}\n"
    try:
        return args.func(args)
    except ValueError as e:        # bad settings or data: one clear line, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
