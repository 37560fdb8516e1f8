"""sim_tasks.py -- placeholder; the demo on-disk format section is final, the rest is being written."""
from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

# ----------------------------------------------------------------------------------------------
# Demo files: one compressed .npz per episode plus index.json in the folder
# ----------------------------------------------------------------------------------------------
# episode_000042.npz holds, for T control steps (observation t is taken before action t):
#   third     uint8   (T, S, S, 3)  third-person RGB
#   wrist     uint8   (T, S, S, 3)  wrist-camera RGB
#   ee_pose   float32 (T, 6)        end-effector xyz (m, world) + rpy (rad)
#   gripper   float32 (T,)          finger opening (m), 0 = closed .. 0.07 = open
#   actions   float32 (T, 7)        delta xyz (m/step), delta rpy (rad/step), gripper cmd
#                                   (GRIPPER_OPEN = -1, GRIPPER_CLOSE = +1)
#   phase     int8    (T,)          expert phase id, index into PHASES
#   subtask   int8    (T,)          index of the ground-truth sub-task the step serves
#   meta      str     ()            JSON: instruction, task, suite, seed, image_size,
#                                   subtasks (list[str]), phases (list[str]), success (bool)
PHASES = ("approach", "grasp", "transport", "place", "retreat")
GRIPPER_OPEN, GRIPPER_CLOSE = -1.0, 1.0
DEMO_KEYS = {"third": np.uint8, "wrist": np.uint8, "ee_pose": np.float32, "gripper": np.float32,
             "actions": np.float32, "phase": np.int8, "subtask": np.int8}


class DemoFileError(ValueError):
    """A demo file is missing, truncated, corrupted or does not follow the format above."""


def save_demo(path: str | Path, episode: dict) -> None:
    """Write one episode atomically (temp file, then rename), so a crash never leaves half a file."""
    path = Path(path)
    arrays = {k: np.asarray(episode[k], dtype=dt) for k, dt in DEMO_KEYS.items()}
    arrays["meta"] = np.array(json.dumps(episode["meta"]))
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(tmp, path)


def load_demo(path: str | Path) -> dict:
    """Read one episode written by save_demo; raise DemoFileError naming the file on any problem."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in (*DEMO_KEYS, "meta") if k not in z.files]
            if missing:
                raise DemoFileError(f"{path}: not a demo file, missing keys {missing}")
            ep = {k: z[k] for k in DEMO_KEYS}
            ep["meta"] = json.loads(str(z["meta"]))
    except DemoFileError:
        raise
    except FileNotFoundError:
        raise DemoFileError(f"{path}: no such demo file") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise DemoFileError(f"{path}: corrupted or truncated demo file ({e}); delete it and "
                            f"regenerate with `python sim_tasks.py demos`") from None
    T = len(ep["actions"])
    for k in DEMO_KEYS:
        if len(ep[k]) != T:
            raise DemoFileError(f"{path}: '{k}' has {len(ep[k])} steps, 'actions' has {T}")
    return ep


def write_index(folder: str | Path, entries: list[dict]) -> None:
    """index.json: one entry per episode {file, task, suite, instruction, seed, steps, success}."""
    folder = Path(folder)
    tmp = folder / "index.json.tmp"
    tmp.write_text(json.dumps({"format": 1, "episodes": entries}, indent=1))
    os.replace(tmp, folder / "index.json")


def load_demo_dir(folder: str | Path) -> list[dict]:
    """Load every episode listed in folder/index.json, in index order."""
    folder = Path(folder)
    index = folder / "index.json"
    if not index.exists():
        raise DemoFileError(f"{folder}: no index.json; generate demos with "
                            f"`python sim_tasks.py demos --out {folder}`")
    try:
        entries = json.loads(index.read_text())["episodes"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise DemoFileError(f"{index}: corrupted index ({e})") from None
    return [load_demo(folder / e["file"]) for e in entries]
