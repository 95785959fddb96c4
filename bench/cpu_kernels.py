"""Does the CPU's choice of floating-point kernels change a run? Measured on one machine by forcing
other kernels through the libraries' own switches.

    python bench/cpu_kernels.py                     # intersection, short-horizon, 3 updates (6.7 min beside the grid)
    python bench/cpu_kernels.py --env roundabout --steps 4608

train.py's runs are bit-reproducible on one machine (test_all.py's resume and seeding tests). But a
library picks its vectorised kernels by the CPU's instruction set, and kernels of another width add
in another order, so another CPU can give another run from the same command and seed. This script
shows which layer that reaches, by running the same thing with the kernels this machine uses and
with the portable ones that a CPU without AVX would get:

  simulator  sha256 of STEPS_SIM steps of 2 envs under a fixed random action sequence (observations,
             rewards), native against numpy's and OpenBLAS's portable kernels
             (NPY_DISABLE_CPU_FEATURES=X86_V3, OPENBLAS_CORETYPE=Prescott)
  training   the weights after --steps steps of `train.py --env ENV --preset short-horizon --seed 0`,
             run twice with PyTorch's native kernels and once with ATEN_CPU_CAPABILITY=default,
             compared bit for bit (and by the largest absolute difference)

If the weights differ with the kernel set, a retrain on another CPU is not expected to repeat a run
to the last digit either; train.py's machine.json records the CPU of every training session for that
reason. The simulator can be equal here and still differ elsewhere: on a CPU with AVX-512 numpy and
OpenBLAS take other paths than the portable ones (bench/exactness_probe.py's two results files: np.dot
fused, np.tan and others not the C library's). Results: bench/results/cpu_kernels.json, with this
machine's checkpoint.machine_info().
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import checkpoint  # noqa: E402
import envs  # noqa: E402

STEPS_SIM = 200
PORTABLE_NUMPY = {"NPY_DISABLE_CPU_FEATURES": "X86_V3", "OPENBLAS_CORETYPE": "Prescott"}
PORTABLE_TORCH = {"ATEN_CPU_CAPABILITY": "default"}


def simulator_digest(env: str) -> str:
    """sha256 of STEPS_SIM steps of 2 in-process envs (seeds 0, 1) under a fixed random action sequence."""
    vec_env = envs.make_vec_env(env, 2, seed=0, asynchronous=False)
    actions = np.random.default_rng(1).integers(0, vec_env.single_action_space.n, size=(STEPS_SIM, 2))
    digest = hashlib.sha256()
    with envs.closing(vec_env):
        vec_env.reset(seed=0)
        for action in actions:
            obs, reward, terminated, truncated, _ = vec_env.step(action)
            for key in sorted(obs):
                digest.update(np.ascontiguousarray(obs[key]).tobytes())
            digest.update(reward.tobytes() + terminated.tobytes() + truncated.tobytes())
    return digest.hexdigest()


def child(extra_env: dict, *argv: str) -> str:
    """Run this script (or train.py) in a fresh process with extra environment variables; its stdout."""
    result = subprocess.run([sys.executable, *argv], cwd=ROOT, env={**os.environ, **extra_env},
                            capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} with {extra_env} failed:\n{result.stderr[-2000:]}")
    return result.stdout


def train_weights(env: str, steps: int, run_dir: Path, extra_env: dict) -> dict:
    child(extra_env, "train.py", "--env", env, "--preset", "short-horizon", "--seed", "0",
          "--total-timesteps", str(steps), "--eval-episodes", "0", "--run-dir", str(run_dir), "--no-progress")
    return checkpoint.current_names(torch.load(run_dir / "policy.pt", weights_only=True)["model"])


def compare(a: dict, b: dict) -> dict:
    return {"bit_equal": all(torch.equal(a[k], b[k]) for k in a),
            "max_abs_difference": max(float((a[k].double() - b[k].double()).abs().max()) for k in a)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="intersection", choices=envs.SCENARIOS, help="scenario (default: intersection)")
    parser.add_argument("--steps", type=int, default=4608, help="training steps per run (default: 3 updates of 24 x 64)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "cpu_kernels.json", help="results file")
    parser.add_argument("--digest-only", action="store_true", help=argparse.SUPPRESS)  # the simulator child
    args = parser.parse_args()
    if args.digest_only:
        print(simulator_digest(args.env))
        return 0
    script = str(Path(__file__).resolve())
    native_sim = child({}, script, "--env", args.env, "--digest-only").strip()
    portable_sim = child(PORTABLE_NUMPY, script, "--env", args.env, "--digest-only").strip()
    with tempfile.TemporaryDirectory() as scratch:
        first, again, portable = (train_weights(args.env, args.steps, Path(scratch) / name, extra)
                                  for name, extra in (("native", {}), ("again", {}), ("portable", PORTABLE_TORCH)))
    result = {
        "simulator": {"steps": STEPS_SIM, "native_sha256": native_sim, "portable_sha256": portable_sim,
                      "portable_settings": PORTABLE_NUMPY, "equal": native_sim == portable_sim},
        "training": {"command": f"python train.py --env {args.env} --preset short-horizon --seed 0 "
                                f"--total-timesteps {args.steps} --eval-episodes 0 --run-dir RUN_DIR --no-progress",
                     "native_against_native": compare(first, again),
                     "native_against_portable": {**compare(first, portable), "portable_settings": PORTABLE_TORCH}},
    }
    record = {"command": "python bench/cpu_kernels.py " + " ".join(sys.argv[1:]),
              "machine": checkpoint.machine_info(), "result": result}
    print(json.dumps(result, indent=2))
    checkpoint.write_atomic(args.out, json.dumps(record, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
