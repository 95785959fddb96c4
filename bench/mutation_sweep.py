"""Does each test catch the fault it is there for? Deliberate faults, one at a time, in a clean copy of
the repository's committed code: each must make the tests selected beside it fail.

    python bench/mutation_sweep.py               # every fault: about 30-40 min on 2 cores
    python bench/mutation_sweep.py --only ppo.py # the faults of one file
    python bench/mutation_sweep.py --list        # what would run

A fault is a small change a slip of the hand could make: a flipped sign, a dropped mask, `<` for `<=`,
a rule loosened, a line gone. Each runs `pytest test_all.py -x -k TESTS` in a `git clone` of HEAD (so
uncommitted changes are not swept) and counts as caught when the tests fail. The few listed as
equivalent change no result (say `a * b` for `b * a`) and are expected to pass; the sweep shows that too.

Writes bench/results/mutations.json (--out): the commit, and per fault its file, change, tests and
verdict ("caught", "missed", "equivalent", or "not found" when the code it changes has moved).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results" / "mutations.json"


@dataclass(frozen=True)
class Fault:
    file: str               # relative to the repository
    find: str               # the code as it is (must occur exactly once)
    replace: str            # the fault
    tests: str              # pytest -k expression of the tests that must catch it
    equivalent: str | None = None  # why the change gives the same results, where it does


FAULTS = (
    Fault("ppo.py",
          "cut = truncated & ~terminated",
          "cut = truncated",
          tests="ppo or gae or rollout or bootstrap or truncat",
          equivalent="a crash at the time limit is zeroed again by the termination mask; only one extra "
                     "forward pass"),
    Fault("ppo.py",
          "buffer.next_values.copy_(torch.where(cut_at, final_values, following))",
          "buffer.next_values.copy_(following)",
          tests="ppo or gae or rollout or bootstrap or truncat"),
    Fault("ppo.py",
          "not_ended[t] * next_advantage",
          "next_advantage",
          tests="ppo or gae"),
    Fault("ppo.py",
          "gamma * next_values[t] * not_terminated[t]",
          "gamma * next_values[t]",
          tests="ppo or gae"),
    Fault("ppo.py",
          "surrogate = torch.min(",
          "surrogate = torch.max(",
          tests="ppo or loss or clip"),
    Fault("ppo.py",
          "approx_kl = ((ratio - 1) - log_ratio).mean()",
          "approx_kl = (-log_ratio).mean()",
          tests="ppo or loss or kl"),
    Fault("ppo.py",
          "return torch.max(unclipped, (clipped - returns) ** 2).mean()",
          "return torch.min(unclipped, (clipped - returns) ** 2).mean()",
          tests="ppo or loss or clip"),
    Fault("ppo.py",
          "if len(advantages) < 2:",
          "if len(advantages) < 1:",
          tests="normalised_per_minibatch"),
    Fault("ppo.py",
          "(advantages.std() + 1e-8)",
          "(advantages.std() + 1e-3)",
          tests="ppo or normalis or adv"),
    Fault("ppo.py",
          "loss = pg_loss + vf_coef * v_loss - ent_coef * ent",
          "loss = pg_loss + vf_coef * v_loss + ent_coef * ent",
          tests="ppo or update or entropy"),
    Fault("ppo.py",
          "following = torch.cat([buffer.values[1:], last_value.unsqueeze(0)])",
          "following = torch.cat([buffer.values[:-1], last_value.unsqueeze(0)])",
          tests="ppo or gae or rollout or bootstrap"),
    Fault("ppo.py",
          "return float(\"nan\") if var == 0 else float(1 - (target - predicted).var() / var)",
          "return float(\"nan\") if var == 0 else float(1 - (target - predicted).var())",
          tests="ppo or explained"),
    Fault("ppo.py",
          "order = torch.randperm(n, device=batch[\"b_actions\"].device)",
          "order = torch.arange(n, device=batch[\"b_actions\"].device)",
          tests="ppo or update or minibatch"),
    Fault("ppo.py",
          "grad_norm = nn.utils.clip_grad_norm_(params, max_grad_norm)",
          "grad_norm = nn.utils.clip_grad_norm_(params, 1e9)",
          tests="ppo or update or grad"),
    Fault("ppo.py",
          "if target_kl is not None and approx_kl > target_kl:",
          "if target_kl is not None and approx_kl > 2 * target_kl:",
          tests="ppo or update or kl"),
    Fault("ppo.py",
          "clipfrac = ((ratio - 1).abs() > clip_coef).float().mean()",
          "clipfrac = ((ratio - 1) > clip_coef).float().mean()",
          tests="ppo or loss or clip"),
    Fault("perceiver.py",
          "ignore = ~present & any_present.unsqueeze(1)",
          "ignore = ~present",
          tests="perceiver or attention or mask or padding or absent"),
    Fault("perceiver.py",
          "out = out * keep ",
          "out = out ",
          tests="perceiver or attention or mask or padding or absent"),
    Fault("perceiver.py",
          "folded = folded.transpose(0, 1).reshape(N * h, D) / math.sqrt(d)",
          "folded = folded.transpose(0, 1).reshape(N * h, D) / math.sqrt(D)",
          tests="perceiver or attention"),
    Fault("perceiver.py",
          "per_head = per_head.reshape(B, N, D) + b_v",
          "per_head = per_head.reshape(B, N, D)",
          tests="perceiver or attention"),
    Fault("perceiver.py",
          "scores = queries @ keys.transpose(-2, -1) / math.sqrt(d)",
          "scores = queries @ keys.transpose(-2, -1) / math.sqrt(D)",
          tests="perceiver or attention"),
    Fault("perceiver.py",
          "features = torch.cat([attended.flatten(1), ego], dim=-1)",
          "features = torch.cat([attended.mean(1).repeat(1, attended.shape[1]), ego], dim=-1)",
          tests="perceiver or attention or pooling"),
    Fault("perceiver.py",
          "return self.norm(self.mlp(others))",
          "return self.mlp(others)",
          tests="perceiver or encoder or layernorm or paper_sizes or parameter"),
    Fault("perceiver.py",
          "nn.init.orthogonal_(heads.policy_out.weight, gain=0.01)",
          "nn.init.orthogonal_(heads.policy_out.weight, gain=1.0)",
          tests="perceiver or init"),
    Fault("envs.py",
          "relative[:, 5] = s_i * c_e - c_i * s_e",
          "relative[:, 5] = c_i * s_e - s_i * c_e",
          tests="envs or observation or relative or kinematics"),
    Fault("envs.py",
          "relative[:, 4] = c_i * c_e + s_i * s_e",
          "relative[:, 4] = c_i * c_e - s_i * s_e",
          tests="envs or observation or relative or kinematics"),
    Fault("envs.py",
          "order = np.argsort(distances, kind=\"stable\")",
          "order = np.argsort(-distances, kind=\"stable\")",
          tests="true_relative_states"),
    Fault("envs.py",
          "        ego_state[:2] = np.clip(ego_state[:2], -EGO_POSITION_BOUND, EGO_POSITION_BOUND)\n",
          "",
          tests="ego_position_is_clipped"),
    Fault("envs.py",
          "lane_id = current if abs(reference - current) <= 0.5 else int(np.round(reference))",
          "lane_id = current if abs(reference - current) < 0.5 else int(np.round(reference))",
          tests="envs or nine or half or lateral or lane"),
    Fault("envs.py",
          "LATERAL_SHIFT = {\"LEFT_HALF\": -0.5,",
          "LATERAL_SHIFT = {\"LEFT_HALF\": -1.0,",
          tests="envs or nine or half or lateral or lane"),
    Fault("envs.py",
          "return np.linspace(coarse[0], coarse[-1], 2 * (len(coarse) - 1) + 1)",
          "return np.linspace(coarse[0], coarse[-1], 2 * len(coarse))",
          tests="envs or nine or speed or grid"),
    Fault("envs.py",
          "if not 0 <= index_after < vehicle.target_speeds.size:",
          "if not 0 <= index_after <= vehicle.target_speeds.size:",
          tests="available_actions_leave"),
    Fault("envs.py",
          "index = self.speed_to_index(self.speed) + SPEED_SHIFT[action]",
          "index = self.speed_index + SPEED_SHIFT[action]",
          tests="current_speed_not"),
    Fault("envs.py",
          "            if not 0 <= self.lateral_reference() <= self._lane_count(self.target_lane_index) - 1:"
          "\n                self.lateral_offset = 0.0\n\n    def steering_control",
          "            if False:\n                self.lateral_offset = 0.0\n\n    def steering_control",
          tests="dropped_where_the_road"),
    Fault("envs.py",
          "lateral_speed_command = -self.KP_LATERAL * (lane_coords[1] - self.lateral_offset)",
          "lateral_speed_command = -self.KP_LATERAL * (lane_coords[1] + self.lateral_offset)",
          tests="envs or nine or half or offset or steering or lockstep"),
    Fault("envs.py",
          "steering = fastsim.steering_control(vehicle, frame, frame.kin(vehicle), vehicle.target_lane_index,"
          " known,\n                                        vehicle.lateral_offset)",
          "steering = fastsim.steering_control(vehicle, frame, frame.kin(vehicle), vehicle.target_lane_index,"
          " known,\n                                        0.0)",
          tests="envs or nine or half or offset or lockstep or fastsim"),
    Fault("envs.py",
          "                mask[: len(nearest)] = 1.0",
          "                mask[:] = 1.0",
          tests="true_relative_states or perception_distance"),  # padding: the latter has free slots
    Fault("envs.py",  # the vector env's workers: an ended episode must restart in the returned observation
          "obs, info = reset_obs, {\"final_info\": info, \"final_obs\": obs, **reset_info}",
          "info = {\"final_info\": info, \"final_obs\": obs, **reset_info}",
          tests="worker or final_obs or env_workers"),
    Fault("envs.py",
          "last_obs[i], info = env.reset(seed=seeds[i], options=options)",
          "last_obs[i], info = env.reset(seed=seeds[0], options=options)",
          tests="worker or final_obs or env_workers"),
    Fault("envs.py",
          "return [[per_env[i] for i in share] for share in self.shares]",
          "return [[per_env[i] for i in reversed(share)] for share in self.shares]",
          tests="worker or final_obs or env_workers"),
    Fault("envs.py",
          "            if not ok:\n                raise reply",
          "            if not ok:\n                pass",
          tests="worker or final_obs or env_workers"),
    Fault("baselines.py",
          "per_vehicle = per_vehicle * present.unsqueeze(-1).to(per_vehicle.dtype)",
          "per_vehicle = per_vehicle",
          tests="baseline or deepset or lffds or padding or invarian"),
    Fault("baselines.py",
          "return per_vehicle.sum(dim=1)",
          "return per_vehicle.mean(dim=1)",
          tests="baseline or deepset or lffds or padding or invarian"),
    Fault("baselines.py",
          "return torch.sin(math.pi * F.linear(x, self.weight, self.bias))",
          "return torch.sin(F.linear(x, self.weight, self.bias))",
          tests="baseline or lffds or fourier"),
    Fault("baselines.py",
          "self.bias = nn.Parameter(torch.empty(out_features).uniform_(-1.0, 1.0))",
          "self.bias = nn.Parameter(torch.zeros(out_features))",
          tests="baseline or lffds or fourier"),
    Fault("baselines.py",
          "attended = (self.combine(heads_out) + ego_emb) / 2",
          "attended = self.combine(heads_out) + ego_emb",
          tests="baseline or ego_attention or ego"),
    Fault("baselines.py",
          "scores = (q @ k.transpose(-2, -1)) / math.sqrt(d)",
          "scores = (q @ k.transpose(-2, -1)) / math.sqrt(E)",
          tests="baseline or ego_attention or attention"),
    Fault("baselines.py",
          "ego_and_present = torch.cat([present.new_ones(B, 1), present], dim=1)",
          "ego_and_present = torch.cat([present.new_zeros(B, 1) | present.any(1, keepdim=True), present], "
          "dim=1)",
          tests="baseline or ego_attention or attention or padding or empty"),
    Fault("baselines.py",
          "return weights.mean(dim=1)[:, 1:]",
          "return weights.mean(dim=1)[:, :-1]",
          tests="baseline or ego_attention or attention or weights"),
    Fault("baselines.py",
          "self.ego_encoder = mlp((ego_dim, config.ego_width))",
          "self.ego_encoder = mlp((ego_dim, config.ego_width, config.ego_width))",
          tests="baseline or deepset or paper_sizes or parameter"),
    Fault("checkpoint.py",
          "    os.replace(temporary, path)",
          "    os.replace(temporary, path) if False else path.write_bytes(temporary.read_bytes())",
          tests="atomic or checkpoint or crash or resume"),
    Fault("checkpoint.py",
          "kept = [row for row in rows if None not in row.values() and int(float(row[\"global_step\"])) <= "
          "global_step]",
          "kept = [row for row in rows if int(float(row[\"global_step\"])) <= global_step]",
          tests="resume or rows or csv or crash"),
    Fault("checkpoint.py",
          "kept = [row for row in rows if None not in row.values() and int(float(row[\"global_step\"])) <= "
          "global_step]",
          "kept = [row for row in rows if None not in row.values()]",
          tests="resume or rows or csv or crash"),
    Fault("checkpoint.py",
          "    set_rng_state(saved[\"rng\"])  # last: building the network and the envs drew from the RNGs",
          "    pass",
          tests="resume or exact"),
    Fault("checkpoint.py",
          "    tracker.load_state_dict({k: v.numpy() for k, v in saved[\"episode_tracker\"].items()})",
          "    pass",
          tests="resume or exact or tracker"),
    Fault("checkpoint.py",
          "    sessions = [s for s in sessions if isinstance(s, dict) and s.get(\"from_step\", 0) < "
          "global_step]",
          "    sessions = [s for s in sessions if isinstance(s, dict)]",
          tests="machine"),
    Fault("train.py",
          "evaluate_now = step // args.eval_every > (step - batch_size) // args.eval_every",
          "evaluate_now = step // args.eval_every >= (step - batch_size) // args.eval_every",
          tests="train or eval or smoke or cli"),
    Fault("train.py",
          "                evaluate_now |= step >= args.total_timesteps\n",
          "",
          tests="train or eval or smoke or cli"),
    Fault("train.py",
          "optimizer.param_groups[0][\"lr\"] = args.learning_rate * (1 - counters[\"update\"] / num_updates)",
          "optimizer.param_groups[0][\"lr\"] = args.learning_rate * (1 - (counters[\"update\"] + 1) / "
          "num_updates)",
          tests="anneal or learning_rate"),
    Fault("train.py",
          "next_obs, _ = train_envs.reset(seed=args.seed)",
          "next_obs, _ = train_envs.reset(seed=0)",
          tests="seed_plus_i"),
    Fault("train.py",
          "                checkpoint.keep_rows_up_to(run_dir / log_file, counters[\"global_step\"])",
          "                pass",
          tests="resume or exact or rows or csv"),
    Fault("train.py",
          "if evaluate_now or stop.received or 0 < args.checkpoint_minutes <= minutes:",
          "if evaluate_now or 0 < args.checkpoint_minutes <= minutes:",
          tests="resume or signal or stop or interrupt or checkpoint"),
    Fault("evaluate.py",
          "    source = info[\"final_info\"] if ended else info",
          "    source = info",
          tests="evaluate or evaluation or episode or crash"),
    Fault("evaluate.py",
          "        \"velocity\": speed_sum / lengths,",
          "        \"velocity\": speed_sum / np.maximum(lengths - 1, 1),",
          tests="evaluate or evaluation or episode or velocity"),
    Fault("evaluate.py",
          "                obs, _ = vec_env.reset(seed=reset_seeds, options={\"reset_mask\": reseed})",
          "                pass",
          tests="evaluate or evaluation or episode or seed or n_envs"),
    Fault("evaluate.py",
          "                    generators[i] = sampler(next_episode)",
          "                    pass",
          tests="evaluate or evaluation or sampl or n_envs"),
    Fault("evaluate.py",
          "        \"arrival_rate\": mean(\"arrived\"),",
          "        \"arrival_rate\": mean(\"crashed\"),",
          tests="evaluate or evaluation or arriv or intersection"),
    Fault("evaluate.py",
          "        return float(np.std(episodes_dict[key]))",
          "        return float(np.std(episodes_dict[key], ddof=1))",
          tests="evaluate or evaluation or summar or std"),
    Fault("evaluate.py",
          "            and earlier.get(\"episodes\", 0) > new[\"episodes\"]",
          "            and earlier.get(\"episodes\", 0) >= new[\"episodes\"] - 1",
          tests="evaluate or test_json or covers or prefix or kept"),
    Fault("evaluate.py",
          "    same_test = all(earlier.get(key) == new[key] for key in (\"env\", \"model\", \"actions\", "
          "\"max_vehicles\",\n                                                             \"global_step\", "
          "\"greedy\"))",
          "    same_test = all(earlier.get(key) == new[key] for key in (\"env\", \"model\", \"actions\", "
          "\"max_vehicles\",\n                                                             \"greedy\"))",
          tests="covers_a_shorter"),
    Fault("grid.py",
          "        if max_vehicles == envs.DEFAULT_MAX_VEHICLES[env]:\n            max_vehicles = None  # the"
          " same run as the default one\n",
          "",
          tests="grid"),
    Fault("grid.py",
          "        if preset == budget.presets[env]:\n            preset = None\n",
          "",
          tests="papers_runs_once"),
    Fault("grid.py",
          "        for seed in seeds[:budget.scalability_seeds]:",
          "        for seed in seeds:",
          tests="grid"),
    Fault("grid.py",
          "    only_scalability = spec.groups == (\"scalability\",)",
          "    only_scalability = \"scalability\" in spec.groups",
          tests="grid"),
    Fault("grid.py",
          "    return (test.get(\"global_step\", 0) >= budget.steps[spec.env]\n            and "
          "test.get(\"episodes\") == test_episodes_for(spec, budget))",
          "    return (test.get(\"global_step\", 0) >= budget.steps[spec.env])",
          tests="grid"),
    Fault("grid.py",
          "    return \"untested\" if step >= steps else \"interrupted\"",
          "    return \"untested\" if step > steps else \"interrupted\"",
          tests="grid"),
    Fault("grid.py",
          "        return [sys.executable, \"train.py\", \"--resume\", str(run_dir), \"--total-timesteps\", "
          "str(steps), \"--no-progress\"]",
          "        return [sys.executable, \"train.py\", \"--resume\", str(run_dir), \"--no-progress\"]",
          tests="grid"),
    Fault("bench/intervals.py",
          "half = t_quantile((1 + LEVEL) / 2, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values))",
          "half = t_quantile((1 + LEVEL) / 2, len(values) - 1) * values.std() / math.sqrt(len(values))",
          tests="claim or comparison or quantile"),
    Fault("bench/intervals.py",
          "va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)",
          "va, vb = a.var(ddof=1), b.var(ddof=1)",
          tests="claim or comparison or quantile"),
    Fault("bench/intervals.py",
          "df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))",
          "df = len(a) + len(b) - 2",
          tests="claim or comparison or quantile"),
    Fault("bench/intervals.py",
          "low, high = (middle, high) if _t_cdf(middle, df) < p else (low, middle)",
          "low, high = (middle, high) if _t_cdf(middle, df) > p else (low, middle)",
          tests="claim or comparison or quantile"),
    Fault("bench/intervals.py",
          "4 * density[1:-1:2].sum() + 2 * density[2:-1:2].sum()",
          "2 * density[1:-1:2].sum() + 4 * density[2:-1:2].sum()",
          tests="claim or comparison or quantile"),
    Fault("bench/intervals.py",
          "return \"confirmed\" if low > 0 else \"contradicted\" if high < 0 else \"inconclusive\"",
          "return \"confirmed\" if low >= 0 else \"contradicted\" if high < 0 else \"inconclusive\"",
          tests="claim or comparison or quantile"),
    Fault("bench/intervals.py",
          "return \"contradicted\" if \"contradicted\" in verdicts else \"inconclusive\"",
          "return \"inconclusive\"",
          tests="claim or comparison or quantile"),
    Fault("bench/claims.py",
          "verdict = direction_verdict(*sorted((sign * low, sign * high)))",
          "verdict = direction_verdict(low, high)",
          tests="claim or comparison"),
    Fault("bench/claims.py",
          "inside = low <= 28.5 <= high",
          "inside = low <= 28.5",
          tests="claim or comparison"),
    Fault("bench/claims.py",
          "share = [KEEPS * v for v in rows[small][\"velocity\"][\"per_seed\"]]",
          "share = rows[small][\"velocity\"][\"per_seed\"]",
          tests="claim or comparison"),
    Fault("bench/claims.py",
          "parts.append(_part(rows, (s, dp), (s, safest), \"early_termination\",",
          "parts.append(_part(rows, (s, safest), (s, dp), \"early_termination\",",
          tests="claim or comparison"),
    Fault("bench/claims.py",
          "for k in keys if k not in rows or rows[k][\"seeds\"] < need(k)]",
          "for k in keys if k not in rows or rows[k][\"seeds\"] < need(k) - 1]",
          tests="claim or comparison"),
    Fault("bench/claims.py",
          "+ [_part(rows, lf, dp, \"velocity\")])",
          "+ [_part(rows, dp, lf, \"velocity\")])",
          tests="claim or comparison"),
    Fault("bench/claims.py",
          "_, low, _ = mean_interval([v for _, v in curve[-5:]])",
          "_, low, _ = mean_interval([v for _, v in curve[-1:]])",
          tests="5e5_steps_claim"),
    Fault("bench/claims.py",
          "difference, low, high = welch_interval(v[len(v) // 2:], v[:len(v) // 2])",
          "difference, low, high = welch_interval(v[:len(v) // 2], v[len(v) // 2:])",
          tests="table_three"),
    Fault("bench/comparison.py",
          "return values.std(axis=axis, ddof=1) if count > 1 else",
          "return values.std(axis=axis) if count > 1 else",
          tests="claim or comparison"),
    Fault("bench/claims.py",
          "+ [_part(rows, lf, m, \"velocity\") for m in (ds, ego)])",
          "+ [_part(rows, lf, m, \"velocity\") for m in (ego,)])",
          tests="claim or comparison"),
    Fault("bench/claims.py",  # the own-best claims wait for own_best.SEEDS, not the tables grid's count
          "return judge_seeds if judge_seeds and groups[s] != group else seeds[s]",
          "return seeds[s]",
          tests="own_best"),
    Fault("bench/own_best.py",  # the tables grid keeps its own seeds: its preset's seeds 3-4 go elsewhere
          "if folder == tables and seed not in grid.BUDGETS[\"tables\"].seeds:",
          "if folder == tables and seed not in (0, 1, 2, 3, 4):",
          tests="own_best"),
    Fault("bench/own_best.py",  # every network's seeds 1-2 before any seeds 3-4
          "commands += candidates(scenario) + chosen_seeds(scenario, first)",
          "commands += candidates(scenario) + chosen_seeds(scenario, first + then)",
          tests="own_best"),
    Fault("fastsim/numpy_loops.py",  # the loop's result, not its first operand
          "return builder.load(builder.gep(cells, [ir.Constant(i64, nin)]))",
          "return builder.load(builder.gep(cells, [ir.Constant(i64, 0)]))",
          tests="five_functions_are_numpys"),
    Fault("fastsim/numpy_loops.py",  # the float64 loop, not the ufunc's first (half-precision) one
          "    index = ufunc.types.index(signature)\n",
          "    index = 0\n",
          tests="five_functions_are_numpys"),
    Fault("fastsim/batched.py",
          "free = comfort_acc_max * (1 - np.power(np.where(0 > speed, 0.0, speed) / "
          "np.abs(_not_zero(target)), delta))",
          "free = comfort_acc_max * (1 - np.power(speed / np.abs(_not_zero(target)), delta))",
          tests="batch"),
    Fault("fastsim/batched.py",
          "    d_star = d0 + speed_e * tau + speed_e * dv / two_sqrt_ab",
          "    d_star = d0 + speed_e * tau + dv * speed_e / two_sqrt_ab",
          tests="batch",
          equivalent="IEEE multiplication is commutative: the same bits"),
    Fault("fastsim/batched.py",
          "    dv_y = speed_e * sin_e - speed_f * np.sin(heading_f)",
          "    dv_y = speed_e * sin_e - speed_f * np.sin(heading_e)",
          tests="batch"),
    Fault("fastsim/kernels.py",
          "if s <= s_v and (front < 0 or s_v <= s_front):",
          "if s <= s_v and (front < 0 or s_v < s_front):",
          tests="(compiled or kernel) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "if s_v < s and (rear < 0 or s_v > s_rear):",
          "if s_v < s and (rear < 0 or s_v >= s_rear):",
          tests="(compiled or kernel) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "                                new_target = lane_i\n                                break",
          "                                break",
          tests="(compiled or kernel) and not c_librarys"),
    Fault("fastsim/compiled.py",  # the small frames' acts on the copies must still be decided by size
          "    minimum = 1 if kernels._LIBM_EXACT else NUMPY_ACTS_MIN_VEHICLES",
          "    minimum = 1",
          tests="few_vehicles or (compiled and not c_librarys)"),
    Fault("fastsim/compiled.py",
          "            v.timer = 0\n",
          "            v.timer = 0.0\n",
          tests="(compiled or kernel) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "    dv = (0.0 + dv_x * cos_e) + dv_y * sin_e  # np.dot, the unfused rule",
          "    dv = 0.0 + dv_x * cos_e  # np.dot, the unfused rule",
          tests="(compiled or kernel) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "> half_a + facts[j, 4] + speed_a * dt + slack:",
          "> half_a + facts[j, 4] + slack:",
          tests="(compiled or kernel) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "            if not (facts[i, 7] or facts[j, 7]) or not (facts[i, 8] and facts[j, 8]):",
          "            if not (facts[i, 7] and facts[j, 7]) or not (facts[i, 8] and facts[j, 8]):",
          tests="(compiled or kernel) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "return direction * (phi - start_phase) * radius, direction * (radius - r)",
          "return direction * (phi - start_phase) * radius, direction * (r - radius)",
          tests="(compiled or kernel or curved) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "        r = r - lanes[lane, L_AMPLITUDE] * np.sin(",
          "        r = r + lanes[lane, L_AMPLITUDE] * np.sin(",
          tests="(compiled or kernel or curved) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "    return phi + PI / 2 * direction\n",
          "    return phi - PI / 2 * direction\n",
          tests="(compiled or kernel or curved) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "ahead = s_all[new_target, i] + table[i, V_SPEED] * table[i, V_TAU_PURSUIT]",
          "ahead = s_all[new_target, i]",
          tests="(compiled or kernel or curved) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "        if s_all[target, i] > lanes[target, L_LENGTH] - lanes[target, L_VEHICLE_LENGTH] / 2:\n            return i",
          "        if False:\n            return i",
          tests="(compiled or kernel or curved) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "                        return i  # _mobil's route check reads lane ids: the copy's",
          "                        pass",
          tests="(compiled or kernel or curved) and not c_librarys"),
    Fault("fastsim/compiled.py",
          "    if cached[2] is None or not all(map(operator.is_, flat, cached[2])):",
          "    if cached[2] is None:",
          tests="(compiled or kernel or curved or act_lanes) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "lateral + lanes[lane, L_AMPLITUDE] * np.sin(lanes[lane, L_PULSATION] * s + lanes[lane, L_PHASE])",
          "lanes[lane, L_AMPLITUDE] * np.sin(lanes[lane, L_PULSATION] * s)",
          tests="(compiled or kernel or curved or prediction) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "            while k + 1 < route_lengths[i] and longitudinal > lanes[lane, L_LENGTH]:",
          "            while k + 2 < route_lengths[i] and longitudinal > lanes[lane, L_LENGTH]:",
          tests="(compiled or kernel or curved or prediction) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "                if math.sqrt(dx * dx + dy * dy) > reach[i] + slack:",
          "                if math.sqrt(dx * dx + dy * dy) > reach[i]:",
          tests="(compiled or kernel or curved or apart or conflict) and not c_librarys"),
    # numpy's part of the compiled frames (the functions whose C-library results may differ from numpy's)
    Fault("fastsim/kernels.py",
          "    return numpy_loops.arctan(1 / 2 * numpy_loops.tan(steering))  # Vehicle.step's slip angle",
          "    return numpy_loops.arctan(numpy_loops.tan(steering))  # Vehicle.step's slip angle",
          tests="compiled or kernel or curved"),
    Fault("fastsim/kernels.py",
          "    return np.arctan2(y - cy, x - cx)",
          "    return np.arctan2(y - cy, cx - x)",
          tests="(compiled or kernel or curved) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "    return np.arctan(amplitude * pulsation * np.cos(pulsation * s + phase))",
          "    return np.arctan(amplitude * pulsation * np.cos(pulsation * s))",
          tests="(compiled or kernel or curved) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "            out[sine, O_HEADING] = out[sine, O_HEADING] + _sine_atans(lanes, target[sine], out[sine, O_AHEAD])",
          "            pass",
          tests="(compiled or kernel or curved) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "        heading_ref = out[i, O_HEADING] + _k_clip(heading_command[i], -PI / 4, PI / 4)",
          "        heading_ref = out[i, O_HEADING] + heading_command[i]",
          tests="(compiled or kernel or curved) and not c_librarys"),
    Fault("fastsim/compiled.py",
          "np.arctan(1 / 2 * np.tan(motion[:, 0]))",
          "np.arctan(np.tan(motion[:, 0]))",
          tests="(compiled or kernel or curved) and not c_librarys"),
    Fault("fastsim/kernels.py",
          "                      _k_neighbours(s_all, on_all, i, int(lanes[lane_i, L_LEFT]))[1] if lanes[lane_i, L_LEFT] >= 0 else -1,",
          "                      -1,",
          tests="(compiled or kernel or curved) and not c_librarys"),
)


def run_fault(fault: Fault, clone: Path, timeout: float) -> dict:
    """Apply one fault in the clone, run its tests, restore the file; the verdict and how long it took."""
    path = clone / fault.file
    original = path.read_text()
    if original.count(fault.find) != 1:
        return {**asdict(fault), "verdict": "not found", "seconds": 0.0}
    path.write_text(original.replace(fault.find, fault.replace))
    start = time.monotonic()
    try:
        command = [sys.executable, "-m", "pytest", "test_all.py", "-x", "-q", "-p", "no:cacheprovider",
                   "-k", fault.tests]
        result = subprocess.run(command, cwd=clone, capture_output=True, text=True, timeout=timeout)
        failed = result.returncode == 1  # 0: all passed; 5: no test selected; others: pytest itself broke
        if result.returncode not in (0, 1):
            verdict = f"error (pytest status {result.returncode})"
        elif fault.equivalent:
            verdict = "equivalent" if not failed else "caught"
        else:
            verdict = "caught" if failed else "missed"
        summary = result.stdout.strip().splitlines()[-1] if result.stdout.strip() else ""
    except subprocess.TimeoutExpired:
        verdict, summary = "error (timed out)", ""
    finally:
        path.write_text(original)
    return {**asdict(fault), "verdict": verdict, "pytest": summary, "seconds": round(time.monotonic() - start, 1)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", metavar="FILE", help="only the faults of these files (e.g. ppo.py)")
    parser.add_argument("--list", action="store_true", help="print the faults and stop")
    parser.add_argument("--timeout", type=float, default=900, help="seconds per fault's tests")
    parser.add_argument("--out", type=Path, default=OUT, help="where the results go")
    args = parser.parse_args(argv)
    files = sorted({f.file for f in FAULTS})
    unknown = [name for name in args.only or () if name not in files]
    if unknown:
        parser.error(f"--only {' '.join(unknown)}: no faults there; files with faults: {', '.join(files)}")
    faults = [f for f in FAULTS if not args.only or f.file in args.only]
    if args.list:
        for fault in faults:
            print(f"{fault.file}: {fault.find!r} -> {fault.replace!r}  [-k {fault.tests}]")
        return 0
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    results = []
    with tempfile.TemporaryDirectory() as scratch:
        clone = Path(scratch) / "repo"
        subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
        for i, fault in enumerate(faults, 1):
            results.append(run_fault(fault, clone, args.timeout))
            print(f"[{i}/{len(faults)}] {results[-1]['verdict']}: {fault.file}: {fault.find.strip()[:70]!r}",
                  flush=True)
    counts = {v: sum(r["verdict"] == v for r in results) for v in sorted({r["verdict"] for r in results})}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"commit": commit, "faults": len(results), "verdicts": counts,
                                    "results": results}, indent=2) + "\n")
    print(f"{len(results)} faults: " + ", ".join(f"{n} {v}" for v, n in counts.items()) + f"; {args.out}")
    return 0 if not any(r["verdict"] == "missed" for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
