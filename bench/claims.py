"""The paper's claims about its comparison (§III-B: training, test), its ablations (§III-C) and its
conclusion, each judged on the runs bench/comparison.py gathers, with its 95 % interval and a verdict.

    import claims
    rows = claims.claims(numbers, cells, budget)   # bench/comparison.py's numbers and cells
    print(claims.claims_table(rows))

A claim comparing networks is judged on the 95 % interval of each difference of seed means (Welch's t over
the training seeds, bench/intervals.py): confirmed where it excludes 0 in the paper's direction,
contradicted where it excludes 0 the other way, inconclusive where it holds 0; a claim of several parts
is confirmed when all are, contradicted when any is. A claim on the runs to the paper's budget, one per
network, has no seeds: its interval is over the runs' test episodes, or for a step read off a training
curve, over the curve's evaluations redrawn from their episodes' mean and std (bench/intervals.py). A
claim about more steps, traffic or episodes than the runs have is not testable at this budget; one whose
cells lack seeds waits (not testable yet). Where the paper contradicts itself, the claim is judged
against its table, and the row says so.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import checkpoint  # noqa: E402
import envs  # noqa: E402
import evaluate  # noqa: E402
import grid  # noqa: E402
from intervals import (DRAWS, LEVEL, combined_verdict, direction_verdict, draws_interval, mean_interval,  # noqa: E402
                       redrawn_curves, t_quantile, welch_interval)  # (beside this script)


KEEPS = 0.5  # "without catastrophic degradation": the largest M keeps at least this share of the smallest's speed
UNITS = {"velocity": " m/s", "return": "", "early_termination": " %"}
DIGITS = {"velocity": 2, "return": 2, "early_termination": 1}
# The paper says higher is better for velocity and return, lower for early termination.
BETTER = {"velocity": 1, "return": 1, "early_termination": -1}


def _name(model: str) -> str:
    return evaluate.MODEL_DISPLAY_NAMES[model]


def _part(rows: dict, a: str, b: str, key: str, label=None) -> dict:
    """'a is better than b on key' (higher velocity or return, lower early termination) as a part of a
    claim: the difference a - b of seed means, its 95 % interval and the verdict. label: how to name a and
    b (default: the networks' names)."""
    label = label or _name
    difference, low, high = welch_interval(rows[a][key]["per_seed"], rows[b][key]["per_seed"])
    sign = BETTER[key]
    verdict = direction_verdict(*sorted((sign * low, sign * high)))
    digits, unit = DIGITS[key], UNITS[key]
    text = (f"{key.replace('_', ' ')} {label(a)} − {label(b)}: {difference:+.{digits}f}{unit} "
            f"[{low:+.{digits}f}, {high:+.{digits}f}]")
    return {"text": text, "verdict": verdict}


def _parts_claim(parts: list[dict]) -> tuple[str, str, str]:
    """(ours, verdict, why) of a claim made of parts: each part's difference and 95 % interval."""
    verdict = combined_verdict([p["verdict"] for p in parts])
    counts = {v: sum(p["verdict"] == v for p in parts) for v in ("confirmed", "contradicted", "inconclusive")}
    why = ", ".join(f"{n} {v}" for v, n in counts.items() if n) + f" of {len(parts)} parts"
    return "; ".join(p["text"] for p in parts), verdict, why


def claims(numbers: dict, cells: dict, budget: grid.Budget, fixed: dict | None = None,
           durations: dict = envs.HIGHWAY_ENV_DURATION, seeds: dict | None = None, judge_on: dict | None = None,
           judge_seeds: int | None = None) -> list[dict]:
    """Every claim of the paper about the comparison, the ablations and its conclusion, judged on cells that
    have all the budget's seeds (scalability: its scalability seeds). Each: scenario, claim, paper (its
    number, and where the paper contradicts itself, which reading is judged), ours (each difference with
    its 95 % interval, Welch's t over seeds), verdict (confirmed, contradicted, inconclusive, not testable at
    this budget; or not testable yet while a cell lacks seeds), why. fixed: fixed_policy_runs(); a verdict
    on cells holding such runs names them. durations, seeds: comparison_cells()' episode lengths and full
    cells' seed counts per scenario (default: the tables grid's). judge_on: scenario -> the group whose rows
    judge its claims in place of "main" ("own-best": each network at its own best); while those cells
    lack seeds (judge_seeds of them, default: the scenario's count), the claim waits and its why gives the
    shared preset's verdict meanwhile."""
    rows_out = []
    judge_on = judge_on or {}
    seeds = seeds or dict.fromkeys(envs.SCENARIOS, len(budget.seeds))
    scalability_seeds = budget.scalability_seeds or len(budget.seeds)

    def waiting_for(rows: dict, keys, full, label) -> str:
        """full: the seeds a cell needs, or a function of its key giving them."""
        need = full if callable(full) else (lambda key: full)
        missing = [f"{label(k)} ({rows[k]['seeds'] if k in rows else 0} of {need(k)} seeds)"
                   for k in keys if k not in rows or rows[k]["seeds"] < need(k)]
        return "waiting for " + ", ".join(missing) if missing else ""

    def judge_when_full(scenario, claim, paper, rows, keys, full, label, judge, meanwhile=None):
        """meanwhile(): a sentence added to a waiting claim's why (or "")."""
        waiting = waiting_for(rows, keys, full, label)
        if waiting:
            rows_out.append(dict(scenario=scenario, claim=claim, paper=paper, ours="",
                                 verdict="not testable yet", why=waiting + (meanwhile() if meanwhile else "")))
            return
        ours, verdict, why = judge(rows)
        rows_out.append(dict(scenario=scenario, claim=claim, paper=paper, ours=ours, verdict=verdict, why=why))

    def add(scenario, claim, paper, group, models, judge, cell_scenarios=None, _shared=False):
        scenarios = cell_scenarios or [scenario]
        groups = {s: group if _shared or group != "main" else judge_on.get(s, group) for s in scenarios}

        def full_count(s) -> int:
            """The seeds a full cell has in scenario s: judge_seeds where judge_on's group judges it."""
            return judge_seeds if judge_seeds and groups[s] != group else seeds[s]
        playing = [run for run in (fixed or {}).get("runs", [])
                   if run["group"] == groups.get(run["env"]) and run["env"] in scenarios and run["model"] in models]

        def judge_and_name_fixed_runs(rows):
            ours, verdict, why = judge(rows)
            if playing:  # they count as they are: a network that learned only full throttle is a result too
                why += ("; " if why else "") + "among the runs, " + _fixed_runs_named(playing) + \
                    " play a fixed policy, episode for episode"
            return ours, verdict, why
        if cell_scenarios:  # a claim over several scenarios: rows keyed (scenario, model)
            rows = {(s, m): numbers.get(f"{groups[s]}/{s}", {})[m] for s in scenarios for m in models
                    if m in numbers.get(f"{groups[s]}/{s}", {})}
            keys = [(s, m) for s in scenarios for m in models]
            label = lambda key: f"{_name(key[1])} ({key[0]})"  # noqa: E731
            full = lambda key: full_count(key[0])  # noqa: E731
        else:
            rows, keys, label = numbers.get(f"{groups[scenario]}/{scenario}", {}), models, _name
            full = full_count(scenario)

        def meanwhile() -> str:
            """While the own-best cells wait: the claim judged on the shared preset's rows, if they are full."""
            if _shared or all(g == group for g in groups.values()):
                return ""
            add(scenario, claim, paper, group, models, judge, cell_scenarios, _shared=True)
            shared = rows_out.pop()
            if shared["verdict"] == "not testable yet":
                return ""
            return (f"; meanwhile at the shared preset: {shared['verdict']}" + (f", {shared['ours']}" if shared["ours"] else ""))
        judge_when_full(scenario, claim, paper, rows, keys, full, label, judge_and_name_fixed_runs, meanwhile)

    dp, ego, ds, lf = "decision_perceiver", "ego_attention", "deepset", "lffds"
    eleven = "" if durations["roundabout"] == envs.DURATION["roundabout"] else \
        f" (judged on highway-env's own {durations['roundabout']} s roundabout)"

    # -- highway (§III-B, Table I)
    def first_evaluation(rows):
        mean, low, high = mean_interval(rows[dp]["velocity"]["per_seed"])
        inside = low <= 28.5 <= high
        return (f"{mean:.2f} m/s [{low:.2f}, {high:.2f}] (test after 1e5 steps)",
                "confirmed" if inside else "contradicted",
                "28.5 m/s lies " + ("inside" if inside else "outside") + " the 95 % interval of our seed mean")
    add("highway", "DecisionPerceiver drives at 28.5 m/s from the first evaluation, at 1e5 steps",
        "28.5 m/s", "main", [dp], first_evaluation)

    # -- the 1e6-step highway runs, one seed each: a step read off a run's evaluations, its 95 % interval over
    # the evaluations' noise (each redrawn from its episodes' mean and std), there being no seeds to go on
    long_highway = {key[2]: cells[key][0] for key in cells if key[:2] == ("1e6", "highway")}
    redraws = f"the interval: the step on {DRAWS:,} redrawn curves, each evaluation redrawn from its episodes' mean and std"

    def curve(model):
        """(steps, velocities, redrawn velocities (DRAWS, evaluations)) of a 1e6-step run's evaluations; each
        network's redraws from a generator of its own, so that a claim's table is the same on every call."""
        rows = checkpoint.read_rows(long_highway[model] / "eval.csv")
        steps, means, stds, episodes = (np.array([float(r[k]) for r in rows])
                                        for k in ("global_step", "velocity_mean", "velocity_std", "episodes"))
        return steps, means, redrawn_curves(means, stds, episodes, np.random.default_rng(grid.MODELS.index(model)))

    def interval_low(curves):
        """Per curve (the last axis): the lower end of the 95 % t interval of its mean, as mean_interval's."""
        n = curves.shape[-1]
        return curves.mean(-1) - t_quantile((1 + LEVEL) / 2, n - 1) * curves.std(-1, ddof=1) / np.sqrt(n)

    def first_reaching(steps, curves, thresholds):
        """Per curve (the last axis): the step of its first evaluation at or above its threshold; inf if none is."""
        above = curves >= np.asarray(thresholds)[..., None]
        return np.where(above.any(-1), steps[above.argmax(-1)], np.inf)

    def steps_text(step: float) -> str:
        return "never" if np.isinf(step) else f"{step:,.0f}"

    def ego_later():
        """The first evaluation at which Ego-attention's velocity reaches the lower end of the 95 % t
        interval of DecisionPerceiver's evaluation velocities (all of them), on the 1e6-step highway runs."""
        _, dp_velocity, dp_draws = curve(dp)
        steps, velocity, draws = curve(ego)
        low = float(interval_low(dp_velocity))
        reached = first_reaching(steps, velocity, low)
        first, last = draws_interval(first_reaching(steps, draws, interval_low(dp_draws)))
        verdict = ("confirmed" if 4e5 <= first and last <= 6e5 else
                   "contradicted" if last < 4e5 or first > 6e5 else "inconclusive")
        interval = f" [{steps_text(first)}, {steps_text(last)}]"
        return ((f"Ego-attention reaches DecisionPerceiver's evaluations ({low:.2f} m/s, the lower end of their "
                 f"95 % interval) at {reached:,.0f} steps{interval}" if np.isfinite(reached) else
                 f"Ego-attention never reaches DecisionPerceiver's evaluations ({low:.2f} m/s, the lower end of "
                 f"their 95 % interval): {velocity[-1]:.2f} m/s at {steps[-1]:,.0f} steps{interval}"), verdict,
                "one run each to 1e6 steps (`--preset highway`, seed 0), their 200-episode evaluations every 1e5; "
                "confirmed where the step's 95 % interval lies in 4e5-6e5 steps, contradicted where it lies "
                f"outside; {redraws}")
    untested = [_name(m) for m in (dp, ego) if m not in long_highway or not (long_highway[m] / "test.json").is_file()]
    if untested:
        rows_out.append(dict(scenario="highway", claim="Ego-attention needs 5e5 steps to match DecisionPerceiver",
                             paper="5e5 steps", ours="", verdict="not testable yet",
                             why=f"waiting for the tested 1e6-step run of {', '.join(untested)} (one seed each, "
                                 f"`python train.py --env highway --preset highway`, `--model` each)"))
    else:
        ours, verdict, why = ego_later()
        rows_out.append(dict(scenario="highway", claim="Ego-attention needs 5e5 steps to match DecisionPerceiver",
                             paper="5e5 steps", ours=ours, verdict=verdict, why=why))

    def converged_at(model) -> tuple[float, float, np.ndarray]:
        """(step, velocity, the step on each redrawn curve): the first evaluation reaching the lower end of
        the 95 % interval of the run's last 5 evaluations' velocities, and that lower end."""
        steps, velocity, draws = curve(model)
        low = float(interval_low(velocity[-5:]))
        return float(first_reaching(steps, velocity, low)), low, first_reaching(steps, draws, interval_low(draws[:, -5:]))

    def set_based_slower():
        at = {m: converged_at(m) for m in (ego, ds, lf)}
        texts, verdicts = [f"{_name(ego)} converges at {at[ego][0]:,.0f} steps ({at[ego][1]:.2f} m/s)"], []
        for m in (ds, lf):
            first, last = draws_interval(at[m][2] - at[ego][2])
            texts.append(f"{_name(m)} converges at {at[m][0]:,.0f} steps ({at[m][1]:.2f} m/s), later by "
                         f"{at[m][0] - at[ego][0]:+,.0f} [{first:+,.0f}, {last:+,.0f}]")
            verdicts.append(direction_verdict(first, last))
        return ("; ".join(texts), combined_verdict(verdicts), "converged: the first evaluation reaching the lower "
                "end of the 95 % interval of the run's last 5; one 1e6-step run each (`--preset highway`, seed 0); "
                + redraws)
    untested = [_name(m) for m in (ego, ds, lf) if m not in long_highway or not (long_highway[m] / "test.json").is_file()]
    claim = "DeepSet and LFFDS converge slower than Ego-attention"
    if untested:
        rows_out.append(dict(scenario="highway", claim=claim, paper="Fig. 3", ours="", verdict="not testable yet",
                             why=f"waiting for the tested 1e6-step run of {', '.join(untested)} (one seed each, "
                                 f"`python train.py --env highway --preset highway`, `--model` each)"))
    else:
        ours, verdict, why = set_based_slower()
        rows_out.append(dict(scenario="highway", claim=claim, paper="Fig. 3", ours=ours, verdict=verdict, why=why))

    def top_two(rows):
        return _parts_claim([_part(rows, top, other, key) for key in ("velocity", "return", "early_termination")
                             for top in (dp, ego) for other in (ds, lf)])
    add("highway", "DecisionPerceiver and Ego-attention rank first and second on velocity, return and early "
        "termination", "Table I", "main", grid.MODELS, top_two)

    def gains(rows):
        return _parts_claim([_part(rows, dp, m, key) for key in ("velocity", "early_termination") for m in (ds, lf)])
    add("highway", "DecisionPerceiver gains 6.2 % velocity and 24.1 % early termination over DeepSet and LFFDS",
        "+6.2 % (29.25 against 27.53 m/s); 0.0 against 8.8 and 18.0 %. The paper contradicts itself: its "
        "\"4.203 % in reward\" is the velocity gain over LFFDS (29.25 / 28.07), and its 24.1 % follows from no "
        "pair of Table I's rates; judged as Table I has it: faster and safer than both",
        "main", [dp, ds, lf], gains)

    # -- intersection (Table II)
    def intersection_speed(rows):
        ours, verdict, why = _parts_claim([_part(rows, dp, m, "velocity") for m in (lf, ds, ego)]
                                          + [_part(rows, lf, m, "velocity") for m in (ds, ego)])
        gain = 100 * (rows[dp]["velocity"]["mean"] / rows[lf]["velocity"]["mean"] - 1)
        return f"{ours}; DecisionPerceiver over LFFDS {gain:+.1f} %", verdict, why
    add("intersection", "DecisionPerceiver fastest, LFFDS second: a 15.4 % gain",
        "8.24 against 7.14 m/s (15.5 % by Table II's digits)", "main", grid.MODELS, intersection_speed)

    def ego_safest(rows):
        return _parts_claim([_part(rows, ego, m, key) for key in ("return", "early_termination") for m in (dp, ds, lf)])
    add("intersection", "Ego-attention achieves a higher reward and the lowest early termination",
        "4.55, 27.4 % against 4.24-4.33, 32.6-43.2 %", "main", grid.MODELS, ego_safest)

    # -- roundabout (Table III)
    def roundabout(rows):
        return _parts_claim([_part(rows, dp, m, "early_termination") for m in (ds, lf)]
                            + [_part(rows, lf, dp, "velocity")])
    add("roundabout", "DecisionPerceiver terminates early less often than DeepSet and LFFDS (about 5x), which are "
        "faster" + eleven,
        "0.0 against 5.4, 5.2 %; 9.95 against 9.77, 10.07 m/s. The paper contradicts itself: its text calls "
        "DeepSet 5 % faster, but Table III has DeepSet slower (9.77); judged as Table III has it: LFFDS faster",
        "main", [dp, ds, lf], roundabout)

    # -- the roundabout at the paper's 3e6 steps: the long runs, one seed each (Fig. 3's last panel), not the
    # 1e5 grid. One seed has no spread over seeds: these intervals are over one run's evaluations or test
    # episodes, so they speak of that run, not of the network. A claim waits for the tested runs of the
    # networks it names, and is judged once they are in.
    long = {key[2]: cells[key][0] for key in cells if key[0] == "3e6"}

    def long_claim(claim, paper, models, judge):
        missing = [_name(m) for m in grid.MODELS
                   if m in models and (m not in long or not (long[m] / "test.json").is_file())]
        if missing:
            rows_out.append(dict(scenario="roundabout", claim=claim, paper=paper, ours="", verdict="not testable yet",
                                 why="waiting for the tested 3e6-step runs of " + ", ".join(missing)
                                     + " (train.py's defaults on the roundabout, one seed, `--model` each)"))
        else:
            ours, verdict, why = judge()
            rows_out.append(dict(scenario="roundabout", claim=claim, paper=paper, ours=ours, verdict=verdict, why=why))

    def steady(models, start):
        """Steady from `start` on: the later half of the run's evaluations minus the earlier half holds 0."""
        parts = []
        for m in models:
            rows = [r for r in checkpoint.read_rows(long[m] / "eval.csv") if float(r["global_step"]) >= start]
            v = np.array([float(r["velocity_mean"]) for r in rows])
            difference, low, high = welch_interval(v[len(v) // 2:], v[:len(v) // 2])
            parts.append((f"velocity {_name(m)}, later − earlier evaluations: {difference:+.2f} m/s "
                          f"[{low:+.2f}, {high:+.2f}], at {v.mean():.2f} m/s on average",  # steady, but how fast
                          "confirmed" if low <= 0 <= high else "contradicted"))
        return ("; ".join(text for text, _ in parts), combined_verdict([v for _, v in parts]),
                f"steady where no change between the halves of the evaluations from {start:.1e} steps shows at "
                f"95 % (Welch over one run's evaluations)")
    long_claim("Ego-attention and DecisionPerceiver reach a steady state at 1.5e6 steps", "Fig. 3",
               (ego, dp), lambda: steady([ego, dp], 1.5e6))
    long_claim("At the paper's settings DeepSet and LFFDS keep a nearly constant velocity through training",
               "Fig. 3 (3e6 steps)", (ds, lf), lambda: steady([ds, lf], 0))

    def top_at_3e6():
        tests = {m: json.loads((long[m] / "test.json").read_text())["per_episode"]["velocity"] for m in grid.MODELS}
        parts = [(top, other, *welch_interval(tests[top], tests[other])) for top in (dp, ego) for other in (ds, lf)]
        return ("; ".join(f"velocity {_name(a)} − {_name(b)}: {d:+.2f} m/s [{lo:+.2f}, {hi:+.2f}]"
                          for a, b, d, lo, hi in parts),
                combined_verdict([direction_verdict(lo, hi) for *_, lo, hi in parts]),
                "the 3e6-step runs' test episodes (Welch over episodes of one run per network)")
    long_claim("DecisionPerceiver and Ego-attention reach the highest and second-highest velocities at 3e6 steps",
               "Fig. 3. The paper contradicts itself: Table III has LFFDS fastest (10.07 against 9.95 and 9.33 m/s)",
               grid.MODELS, top_at_3e6)

    # -- the ablations, on the ablation scenario (§III-C)
    scenario = budget.ablation_scenario

    def higher_return(rows):
        part = _part(rows, "nine", "five", "return", label=lambda a: f"{a} actions")
        return part["text"], part["verdict"], "Welch's t over seeds on the test return"
    judge_when_full(scenario, "Nine actions give a higher accumulated reward than five", "Fig. 5",
                    numbers.get("actions", {}), ["nine", "five"], seeds[scenario], lambda a: f"{a} actions",
                    higher_return)

    def steadier(rows):
        return ("", "not testable at this budget",
                "spikes every 2e5 steps cannot show within 1e5 steps of training")
    judge_when_full(scenario, "Nine actions train more steadily; five show downward spikes every 2e5 steps",
                    "Fig. 5", numbers.get("actions", {}), ["nine", "five"], seeds[scenario], lambda a: f"{a} actions",
                    steadier)

    ms = [str(m) for m in budget.max_vehicles_grid]

    def per_five(rows):
        return ("", "not testable at this budget",
                "the paper raised the traffic density with M by an amount it does not give; here highway-env's "
                "traffic is the same for every M")
    judge_when_full(scenario, "Each +5 observed vehicles lowers the average speed by 15-30 %, the density "
                    "raised with them", "15-30 % per +5 vehicles", numbers.get("scalability", {}), ms,
                    scalability_seeds, lambda m: f"M = {m}", per_five)

    def no_collapse(rows):
        small, large = ms[0], ms[-1]
        kept = np.asarray(rows[large]["velocity"]["per_seed"])
        share = [KEEPS * v for v in rows[small]["velocity"]["per_seed"]]
        difference, low, high = welch_interval(kept, share)
        ratio = rows[large]["velocity"]["mean"] / rows[small]["velocity"]["mean"]
        return (f"M = {large} keeps {100 * ratio:.0f} % of M = {small}'s speed; its speed minus {KEEPS:g} of "
                f"M = {small}'s: {difference:+.2f} m/s [{low:+.2f}, {high:+.2f}]", direction_verdict(low, high),
                f"no catastrophic degradation: the largest M keeps at least {100 * KEEPS:.0f} % of the smallest "
                f"M's speed (the paper's 15-30 % per +5 compounds to 34-61 % kept from 5 to 20)")
    judge_when_full(scenario, "More observed vehicles degrade the speed without catastrophe",
                    "15-30 % per +5 vehicles", numbers.get("scalability", {}), [ms[0], ms[-1]],
                    scalability_seeds, lambda m: f"M = {m}", no_collapse)

    # -- the conclusion (§IV), over the three scenarios
    scenarios = ["highway", "intersection", "roundabout"]

    def lower_collisions(rows):
        parts = []
        for s in scenarios:
            safest = min((ds, lf, ego), key=lambda m: rows[(s, m)]["early_termination"]["mean"])
            parts.append(_part(rows, (s, dp), (s, safest), "early_termination",
                               label=lambda key: f"{_name(key[1])} ({key[0]})"))
        confirmed = sum(p["verdict"] == "confirmed" for p in parts)
        contradicted = sum(p["verdict"] == "contradicted" for p in parts)
        verdict = "confirmed" if confirmed >= 2 else "contradicted" if contradicted >= 2 else "inconclusive"
        return ("; ".join(p["text"] for p in parts), verdict,
                f"against the safest baseline of each scenario, lower in at least two: {confirmed} confirmed, "
                f"{contradicted} contradicted of 3 (the factor 5-8 is not judged)")
    add("all three", "5-8 times lower collision rate than the strongest baseline in two of the three scenarios"
        + eleven,
        "Conclusion. The paper contradicts itself: its tables give no such factor against the safest baseline "
        "(highway 0.0 against 0.0 %, intersection 43.2 against 27.4 %, roundabout 0.0 against 0.0 %)",
        "main", grid.MODELS, lower_collisions, cell_scenarios=scenarios)

    def fastest_everywhere(rows):
        return _parts_claim([_part(rows, (s, dp), (s, m), "velocity", label=lambda key: f"{_name(key[1])} ({key[0]})")
                             for s in scenarios for m in (ds, lf, ego)])
    add("all three", "DecisionPerceiver consistently outperforms the baselines in average velocity" + eleven,
        "Conclusion. The paper contradicts itself: Table III has LFFDS faster on the roundabout (10.07 against "
        "9.95 m/s)", "main", grid.MODELS, fastest_everywhere, cell_scenarios=scenarios)
    return rows_out


def claims_table(rows: list[dict]) -> str:
    lines = ["| scenario | the paper's claim | paper | ours: difference [95 % interval] | verdict |",
             "|---|---|---|---|---|"]
    for row in rows:
        verdict = f"**{row['verdict']}**" + (f": {row['why']}" if row["why"] else "")
        lines.append(f"| {row['scenario']} | {row['claim']} | {row['paper']} | {row['ours']} | {verdict} |")
    return "\n".join(lines)


# The README's copy of the results, between these two lines; `--readme` rewrites it, and a test checks
# that it is what the committed runs give.


def _fixed_runs_named(runs: list[dict]) -> str:
    """"Ego-attention seeds 0, 1, DeepSet seed 1 (keep lane, always faster)" for fixed_policy_runs()'
    runs of one scenario, grouped by the policies they play."""
    groups: dict[str, dict[str, list[int]]] = {}  # policies -> model -> seeds
    for run in runs:
        groups.setdefault(", ".join(run["policies"]), {}).setdefault(_name(run["model"]), []).append(run["seed"])
    return "; ".join(", ".join(f"{model} seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, sorted(seeds)))}"
                               for model, seeds in models.items()) + f" ({policies})"
                     for policies, models in groups.items())
