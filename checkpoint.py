"""What a training run keeps on disk, and how it comes back: the policy, checkpoints for an exact resume, its CSV logs.

    model, policy = checkpoint.load_policy("runs/RUN/policy.pt")   # the trained network, ready to use

    checkpoint.save_checkpoint(run_dir / "checkpoint.pt", args, model, optimizer, counters,
                               train_envs, next_obs, tracker)      # between two updates
    saved = checkpoint.load_checkpoint(run_dir / "checkpoint.pt")  # ValueError (one line) if it is not one
    next_obs, counters = checkpoint.restore(saved, model, optimizer, train_envs, tracker)

policy.pt is small (the network's weights and the settings that rebuild it) and holds only tensors and
plain types, so it loads with weights_only=True and can be shared. checkpoint.pt is what an exact
resume needs: N steps, then a resume to 2N, gives the network that 2N steps in one go give. That takes,
besides the network and the optimizer, every RNG state, the envs' current observation, each episode's
running return and length, and every environment's full simulator state (pickled, lzma-compressed).

Contents, top-down:
  1. atomic writes (a crash mid-write leaves the previous file) and reads that run no code
  2. RNG states (python, numpy, torch), and a block that leaves them as they were
  3. environment snapshots: every worker's simulator state, pickled and compressed
  4. policy.pt: the network alone; args_as_trained and model_from_args rebuild a run's task and network
  5. checkpoint.pt: save, load, restore
  6. eval.csv and train.csv: one row per periodic evaluation, one per update
  7. machine.json: the machine (CPU, PyTorch's kernel set, versions) of each training session
"""

from __future__ import annotations

import csv
import io
import json
import lzma
import os
import pickle
import platform
import random
from pathlib import Path

import numpy as np
import torch

import baselines
import envs

FORMAT = "decision-perceiver/1"
POLICY_FORMAT = "decision-perceiver-policy/1"
REQUIRED = ("model", "optimizer", "args", "global_step", "update", "rng")  # what every checkpoint holds

# --------------------------------------------------------------------------------------------------
# 1. Atomic writes, safe reads
# --------------------------------------------------------------------------------------------------


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write to a temporary file in the same directory, flush it to disk, then rename it over `path`:
    a crash at any point leaves either the old file or the new one, never half of one."""
    path = Path(path)
    temporary = path.with_name(path.name + ".tmp")
    with open(temporary, "wb") as handle:
        handle.write(data.encode() if isinstance(data, str) else data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temporary, path)


def _load(path, what: str) -> dict:
    """torch.load with weights_only=True (tensors and plain types only, no code runs), one-line errors."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ValueError(f"no such file: {path}") from None
    except Exception as error:  # torch raises many types for truncated or foreign files
        raise ValueError(f"not a readable {what} ({_first_line(error)[:200]})") from None
    if not isinstance(state, dict):
        raise ValueError(f"not a train.py {what} (it holds no dict)")
    return state


def _first_line(error: Exception) -> str:
    return str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__


# --------------------------------------------------------------------------------------------------
# 2. RNG states
# --------------------------------------------------------------------------------------------------


def get_rng_state() -> dict:
    """The python, numpy and torch global RNG states, as tensors and plain types (weights_only loads them)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"python": random.getstate(), "torch": torch.get_rng_state(),
            "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}}


def set_rng_state(state: dict) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))


class preserved_rng:
    """`with preserved_rng():` leaves the python, numpy and torch RNGs as they were (evaluation must
    not shift training)."""

    def __enter__(self):
        self.state = get_rng_state()

    def __exit__(self, *exc):
        set_rng_state(self.state)


# --------------------------------------------------------------------------------------------------
# 3. Environment snapshots
# --------------------------------------------------------------------------------------------------


def env_snapshot(vec_env) -> bytes:
    """Every sub-env's full simulator state (road, vehicles, RNG, step counter, wrappers), pickled as
    one list and lzma-compressed.

    `call("env")` returns what the outermost wrapper (gym.make's OrderEnforcing, whose only state is
    "has been reset") wraps, i.e. every inner wrapper and the highway-env env with its np_random.
    A pickled copy continues exactly like the original (trajectories, resets and all). Compression is
    lossless, so the resume stays exact; it pays because most of a state is fastsim's per-road lane
    table, the same in every env of a run, which lzma's 4 MiB window (preset 3) stores once
    (24 roundabout envs: 40 MB of pickles, a few hundred kB compressed, about a second).
    """
    return lzma.compress(pickle.dumps(vec_env.call("env")), preset=3)


def restore_env_snapshot(vec_env, snapshot: bytes | list) -> None:
    if isinstance(snapshot, list):  # one uncompressed pickle per env, as checkpoints before compression hold them
        states = [pickle.loads(state) for state in snapshot]
    else:
        states = pickle.loads(lzma.decompress(snapshot))
    if len(states) != vec_env.num_envs:
        raise ValueError(f"the checkpoint holds {len(states)} environment states for {vec_env.num_envs} envs")
    vec_env.set_attr("env", states)


# --------------------------------------------------------------------------------------------------
# 4. policy.pt
# --------------------------------------------------------------------------------------------------


def args_as_trained(args: dict) -> dict:
    """A run's settings with the ones its args.json predates filled in as that run used them, so an old
    run replays, resumes and evaluates on the task it was trained on. "duration": a run from before
    the setting existed ran highway-env's own episode (11 s on the roundabout, envs.HIGHWAY_ENV_DURATION)
    unless its env_config named one. "attention": DecisionPerceiver's runs before --attention were folded.
    "simulator": "stock" where env_config said {"accelerate": false}, else "fast"."""
    args = dict(args)
    if args.get("model") == "decision_perceiver" and args.get("attention") is None:
        args["attention"] = "folded"  # the only form before --attention existed
    if args.get("simulator") is None:  # before --simulator: env_config's "accelerate" (default true)
        args["simulator"] = "fast" if (args.get("env_config") or {}).get("accelerate", True) else "stock"
    if args.get("duration") is None and args.get("env") in envs.SCENARIOS:
        args["duration"] = (args.get("env_config") or {}).get("duration", envs.HIGHWAY_ENV_DURATION[args["env"]])
    return args


def env_kwargs_from_args(args: dict) -> dict:
    """What envs.make_env / make_vec_env need to rebuild a run's task from its settings."""
    args = args_as_trained(args)
    return {"actions": args.get("actions", "nine"), "max_vehicles": args.get("max_vehicles"),
            "position_scale": args.get("position_scale"),
            "config": {**(args.get("env_config") or {}), "duration": args["duration"],
                       "accelerate": args["simulator"] == "fast"}}


def current_names(weights: dict) -> dict:
    """A state_dict with the names of today's networks: files written before the policy/value MLPs were
    named `policy_value` call them `heads` (beside the attention's `n_heads`, a name that read as both)."""
    return {("policy_value." + k[len("heads."):] if k.startswith("heads.") else k): v for k, v in weights.items()}


def model_from_args(args: dict) -> torch.nn.Module:
    """The network a run's args describe: model name, scenario and action set (the number of actions),
    size settings. ValueError (one line) where they do not make a network."""
    n_actions = envs.n_actions(args["env"], args.get("actions", "nine"))
    sizes = {name: args.get(name) for name in baselines.SIZE_NAMES}
    return baselines.build_model(args["model"], n_actions, attention=args.get("attention"), **sizes)


def save_policy(path: Path, args: dict, model, global_step: int) -> None:
    """policy.pt: the network's weights, the run's settings (which rebuild it and name its task) and
    the step it was trained to; written atomically."""
    buffer = io.BytesIO()
    torch.save({"format": POLICY_FORMAT, "model": model.state_dict(), "args": dict(args),
                "global_step": global_step}, buffer)
    write_atomic(path, buffer.getvalue())


def load_policy(path) -> tuple[torch.nn.Module, dict]:
    """(the network, ready to use, and the file's dict: args, global_step) from policy.pt, or from a
    checkpoint.pt, which holds the same and more. ValueError with a one-line reason for anything else."""
    state = _load(path, "policy file")
    if state.get("format") not in (POLICY_FORMAT, FORMAT) or not {"model", "args"} <= set(state):
        raise ValueError(f"not a train.py policy or checkpoint (expected format {POLICY_FORMAT!r} or {FORMAT!r})")
    try:
        model = model_from_args(state["args"])
    except (KeyError, ValueError, TypeError) as error:
        raise ValueError(f"its args describe no network ({_first_line(error)})") from None
    try:
        model.load_state_dict(current_names(state["model"]))
    except (KeyError, RuntimeError) as error:
        raise ValueError(f"does not match the network its args describe ({_first_line(error)})") from None
    return model, {**state, "args": args_as_trained(state["args"])}


# --------------------------------------------------------------------------------------------------
# 5. checkpoint.pt
# --------------------------------------------------------------------------------------------------


def save_checkpoint(path: Path, args: dict, model, optimizer, counters: dict, train_envs, next_obs: dict,
                    tracker) -> None:
    """checkpoint.pt, written atomically. counters: global_step, update, wall_time_s (all sessions)."""
    state = {
        "format": FORMAT,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "args": dict(args),
        "global_step": counters["global_step"],
        "update": counters["update"],
        "wall_time_s": counters["wall_time_s"],
        "rng": get_rng_state(),
        # what an exact resume needs besides the above
        "env_snapshot": env_snapshot(train_envs),
        "next_obs": {k: torch.from_numpy(np.array(v)) for k, v in next_obs.items()},
        "episode_tracker": {k: torch.from_numpy(v) for k, v in tracker.state_dict().items()},
    }
    buffer = io.BytesIO()
    torch.save(state, buffer)
    write_atomic(path, buffer.getvalue())


def load_checkpoint(path) -> dict:
    """Read a checkpoint.pt written by train.py (torch.load with weights_only=True: tensors and plain
    types only, no code runs; the env snapshot stays compressed bytes); ValueError with a one-line
    reason for anything else."""
    state = _load(path, "checkpoint")
    if state.get("format") != FORMAT:
        raise ValueError(f"not a train.py checkpoint (expected format {FORMAT!r})")
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise ValueError(f"incomplete checkpoint: no {', '.join(missing)}")
    return {**state, "args": args_as_trained(state["args"])}


def restore(saved: dict, model, optimizer, train_envs, tracker) -> tuple[dict, dict]:
    """Put a run back where `saved` left it: network, optimizer, every env's simulator, the episode
    tracker and the RNGs. Returns the envs' observation (the next step's input) and the counters."""
    model.load_state_dict(current_names(saved["model"]))
    optimizer.load_state_dict(saved["optimizer"])
    restore_env_snapshot(train_envs, saved["env_snapshot"] if "env_snapshot" in saved else saved["env_states"])
    tracker.load_state_dict({k: v.numpy() for k, v in saved["episode_tracker"].items()})
    set_rng_state(saved["rng"])  # last: building the network and the envs drew from the RNGs
    next_obs = {k: v.numpy().copy() for k, v in saved["next_obs"].items()}
    counters = {"global_step": saved["global_step"], "update": saved["update"],
                "wall_time_s": saved.get("wall_time_s", 0.0)}
    return next_obs, counters


# --------------------------------------------------------------------------------------------------
# 6. eval.csv and train.csv: one row per periodic evaluation, one per update
# --------------------------------------------------------------------------------------------------
# Plain text beside the TensorBoard events, so that a run's curves can be committed and read without
# TensorBoard: eval.csv the greedy evaluations, train.csv the training episodes that ended during each
# update's rollout (the paper's Fig. 5 plots that training reward) and the update's losses.

EVAL_FIELDS = ("global_step", "episodes", "velocity_mean", "velocity_std", "return_mean", "return_std",
               "early_termination_rate", "crash_rate", "length_mean", "wall_time_s")
TRAIN_FIELDS = ("global_step", "update", "episodes", "return_mean", "length_mean", "early_termination_rate",
                "policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance",
                "learning_rate", "wall_time_s")


def append_row(path: Path, fields: tuple[str, ...], row: dict) -> None:
    """One row appended to a CSV file with these columns (the header first, in a new file)."""
    new = not Path(path).exists()
    with open(path, "a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        if new:
            writer.writeheader()
        writer.writerow(row)


def read_rows(path: Path) -> list[dict]:
    """A CSV file's rows as dicts of strings; [] when there is none."""
    if not Path(path).is_file():
        return []
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def keep_rows_up_to(path: Path, global_step: int) -> None:
    """On resume: drop the rows written after the checkpoint (an evaluation or update whose checkpoint
    never landed, trained again now), and a row with fields missing (a write cut short by a crash)."""
    if not Path(path).is_file():
        return
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        rows, fields = list(reader), reader.fieldnames
    kept = [row for row in rows if None not in row.values() and int(float(row["global_step"])) <= global_step]
    if len(kept) != len(rows):
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=fields)
        writer.writeheader()
        writer.writerows(kept)
        write_atomic(path, text.getvalue())


# --------------------------------------------------------------------------------------------------
# 7. machine.json: which machine trained which steps
# --------------------------------------------------------------------------------------------------
# A resume is exact on the same kind of machine. Another CPU runs other floating-point kernels, in
# the network (PyTorch dispatches on the instruction set, e.g. AVX2 against AVX-512) and in the
# simulator (numpy's np.dot is fused on one CPU and not on another), which round differently, and PPO
# amplifies the last-bit differences within a few updates: the same seed then gives another run.
# machine.json records, per training session, the machine that ran it, so a run says where its
# numbers came from.

MACHINE_KEYS = ("cpu", "torch_cpu_capability", "torch", "numpy", "python")


def machine_info() -> dict:
    """This machine, as far as a run's numbers depend on it: CPU model, PyTorch's kernel set, versions."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as handle:  # Linux: the model name; platform.processor() says "x86_64"
            cpu = next((line.split(":", 1)[1].strip() for line in handle if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "torch": torch.__version__, "numpy": np.__version__, "python": platform.python_version()}


def record_machine(path: Path, global_step: int) -> str | None:
    """Append this session (from global_step on) to machine.json. Sessions that began after the
    checkpoint resumed from are dropped (their steps are trained again). Returns a one-line note when
    the machine differs from the one that trained the steps before, else None."""
    try:
        sessions = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        sessions = []
    sessions = [s for s in sessions if isinstance(s, dict) and s.get("from_step", 0) < global_step]
    this = {"from_step": global_step, **machine_info()}
    write_atomic(path, json.dumps(sessions + [this], indent=2) + "\n")
    if not sessions:
        return None
    before = sessions[-1]
    changed = [f"{key} {before.get(key)!r} -> {this[key]!r}" for key in MACHINE_KEYS if before.get(key) != this[key]]
    if not changed:
        return None
    return (f"note: steps {before.get('from_step', 0):,}-{global_step:,} of this run were trained on another machine "
            f"({'; '.join(changed)}); "
            f"it continues exactly from its checkpoint, but its numbers from here will not equal those that "
            f"machine would have given (floating-point kernels differ between CPUs)")
