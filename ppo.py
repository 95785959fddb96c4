"""Proximal Policy Optimization with Generalized Advantage Estimation, written out in full.

    buffer = RolloutBuffer(num_steps, num_envs, envs.single_observation_space)
    next_obs, episodes = collect_rollout(envs, model, buffer, next_obs, tracker)   # (T, E) storage filled
    advantages, returns = compute_gae(buffer.rewards, buffer.values, buffer.next_values,
                                      buffer.terminations, buffer.episode_ends, gamma, gae_lambda)
    stats = update(model, optimizer, buffer.flatten(advantages, returns), update_epochs=10, ...)

The model is any of the project's networks: model(ego (B,6), others (B,M,6), mask (B,M)) ->
(logits (B,A), value (B,)). The objective (paper eq. 3, Schulman et al. 2017):

    L = E_t[ L_CLIP − c1 · L_V + c2 · S[π] ]      maximised, i.e. loss = policy_loss + c1·value_loss − c2·entropy

Contents, top-down:
  1. rollout storage, shaped (num_steps, num_envs, ...) over the Dict observation
  2. acting and collecting a rollout (truncation bootstraps from V(final_obs))
  3. compute_gae
  4. the three losses as small functions
  5. the update: epochs of shuffled minibatches, gradient clipping, target-KL stop
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from perceiver import OBS_KEYS, model_inputs


class NonFiniteError(RuntimeError):
    """The policy's logits, the loss, the gradient norm or a parameter became NaN or infinite."""


# --------------------------------------------------------------------------------------------------
# 1. Rollout storage
# --------------------------------------------------------------------------------------------------


class RolloutBuffer:
    """One rollout of num_steps steps from num_envs environments; every tensor is (num_steps, num_envs, ...).

    obs[k][t] is the observation the policy acted on at step t. next_values[t] is V(s_{t+1}) where the
    episode goes on and V(final_obs) where it was truncated at t; where it terminated at t it holds the
    next episode's first value, which compute_gae's (1 − term_t) ignores (collect_rollout assembles it
    after the loop). The storage is on the CPU, where the vector env's numpy arrays are.
    """

    def __init__(self, num_steps: int, num_envs: int, observation_space) -> None:
        self.num_steps, self.num_envs = num_steps, num_envs
        T, E = num_steps, num_envs
        self.obs = {k: torch.zeros((T, E, *observation_space[k].shape)) for k in OBS_KEYS}
        self.actions = torch.zeros((T, E), dtype=torch.long)
        self.logprobs = torch.zeros((T, E))
        self.rewards = torch.zeros((T, E))
        self.values = torch.zeros((T, E))
        self.next_values = torch.zeros((T, E))
        self.terminations = torch.zeros((T, E))  # 1.0: the episode terminated at t
        self.episode_ends = torch.zeros((T, E))  # 1.0: terminated or truncated at t

    def flatten(self, advantages: torch.Tensor, returns: torch.Tensor, device="cpu") -> dict:
        """(T, E, ...) -> (T·E, ...): the batch the update samples minibatches from (views on the CPU)."""
        n = self.num_steps * self.num_envs
        batch = {f"b_{k}": v.reshape(n, *v.shape[2:]) for k, v in self.obs.items()}
        batch.update(b_actions=self.actions.reshape(n), b_logprobs=self.logprobs.reshape(n),
                     b_values=self.values.reshape(n), b_advantages=advantages.reshape(n),
                     b_returns=returns.reshape(n))
        return {k: v.to(device) for k, v in batch.items()}


# --------------------------------------------------------------------------------------------------
# 2. Acting and collecting a rollout
# --------------------------------------------------------------------------------------------------


def logprobs_and_entropy(logits: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """log π(a|s) of the given actions and the entropy of π(·|s), from the logits (B, A)."""
    log_p = torch.log_softmax(logits, dim=-1)
    logprob = log_p.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    entropy = -(log_p.exp() * log_p).sum(-1)
    return logprob, entropy


@torch.inference_mode()
def act(model: nn.Module, ego, others, mask) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sample a ~ π(·|s) (global torch RNG): returns (action, log π(a|s), V(s)), each (B,)."""
    logits, value = model(ego, others, mask)
    if not torch.isfinite(logits).all():
        raise NonFiniteError("the policy's logits are NaN or infinite")
    log_p = torch.log_softmax(logits, dim=-1)
    action = torch.multinomial(log_p.exp(), 1).squeeze(-1)
    return action, log_p.gather(-1, action.unsqueeze(-1)).squeeze(-1), value


@torch.inference_mode()
def value_of(model: nn.Module, obs: dict, device="cpu") -> torch.Tensor:
    """V(s) for a batch of numpy observations {"ego", "others", "mask"}."""
    _, value = model(*model_inputs(obs, device))
    return value


class EpisodeTracker:
    """Running return and length of each environment's current episode (numpy, kept across rollouts)."""

    def __init__(self, num_envs: int) -> None:
        self.returns = np.zeros(num_envs)
        self.lengths = np.zeros(num_envs, dtype=np.int64)

    def step(self, reward: np.ndarray, terminated: np.ndarray, truncated: np.ndarray, info: dict) -> list[dict]:
        """Count one vector step; returns one dict per episode it ended: return, length,
        early_termination, crashed (the last two from the episode's final info where the env reports them)."""
        self.returns += reward
        self.lengths += 1
        ended = terminated | truncated
        final_info = info.get("final_info", {})
        finished = [{"return": float(self.returns[i]), "length": int(self.lengths[i]),
                     "early_termination": bool(_info_item(final_info, "early_termination", i, terminated[i])),
                     "crashed": bool(_info_item(final_info, "crashed", i, False))}
                    for i in np.flatnonzero(ended)]
        self.returns[ended] = 0.0
        self.lengths[ended] = 0
        return finished

    def state_dict(self) -> dict:
        return {"returns": self.returns.copy(), "lengths": self.lengths.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.returns[:] = state["returns"]
        self.lengths[:] = state["lengths"]


def _info_item(info: dict, key: str, i: int, default):
    """info[key][i] from a batched vector-env info dict, or default where env i did not report it."""
    if key in info and info.get(f"_{key}", np.ones(len(info[key]), dtype=bool))[i]:
        return info[key][i]
    return default


def collect_rollout(envs, model: nn.Module, buffer: RolloutBuffer, next_obs: dict,
                    tracker: EpisodeTracker, device="cpu") -> tuple[dict, list[dict]]:
    """Fill `buffer` with num_steps steps of a gymnasium vector env that autoresets in SAME_STEP mode.

    Starts from `next_obs` (the envs' current observation) and returns the observation after the
    last step, plus one dict per finished episode (EpisodeTracker.step). Each step t reads
    store -> act -> step -> record; after the loop, next_values is assembled in one place.

    With SAME_STEP autoreset, when an episode ends at step t the vector env has already reset it:
    obs_{t+1} is the next episode's first observation and info["final_obs"][i] (masked by
    info["_final_obs"]) is the observation the episode ended in. So next_values[t] = V(final_obs)
    where the episode was truncated (the time limit cut a trajectory that would have gone on), and
    V(obs_{t+1}) otherwise, which is the next step's stored value, or one extra forward pass after the
    last step. Where the episode terminated there is no future: compute_gae's (1 − term_t) drops the
    bootstrap there, the one place that does.
    """
    final_values = torch.zeros_like(buffer.next_values)                    # (T, E): V(final_obs) where cut
    cut_at = torch.zeros_like(buffer.next_values, dtype=torch.bool)         # (T, E): truncated, not terminated
    episodes = []
    for t in range(buffer.num_steps):
        # store: the observation the policy acts on, (E, ...) per key
        for k in OBS_KEYS:
            buffer.obs[k][t] = torch.from_numpy(next_obs[k])
        # act: a ~ π(·|s_t), log π(a|s_t) and V(s_t), each (E,), on the observation just stored
        action, logprob, value = act(model, *(buffer.obs[k][t].to(device) for k in OBS_KEYS))
        buffer.actions[t], buffer.logprobs[t], buffer.values[t] = action.cpu(), logprob.cpu(), value.cpu()
        # step: every env at once; an episode that ends here is already reset in next_obs
        next_obs, reward, terminated, truncated, info = envs.step(action.cpu().numpy())
        # record: the reward, how episodes ended, and V(final_obs) where the time limit cut one
        buffer.rewards[t], buffer.terminations[t] = torch.from_numpy(reward), torch.from_numpy(terminated)
        buffer.episode_ends[t] = torch.from_numpy(terminated | truncated)
        cut = truncated & ~terminated  # a crash at the time limit is a termination: no bootstrap
        if cut.any():
            idx = np.flatnonzero(cut)
            final_obs = {k: np.stack([info["final_obs"][i][k] for i in idx]) for k in OBS_KEYS}  # (n_cut, ...)
            final_values[t, idx] = value_of(model, final_obs, device).cpu()
            cut_at[t, idx] = True
        episodes += tracker.step(reward, terminated, truncated, info)

    # next_values[t] = V(s_{t+1}), in one place: the next step's value (V(obs_T) after the last step),
    # V(final_obs) where the episode was cut
    last_value = value_of(model, next_obs, device).cpu()                   # (E,)
    following = torch.cat([buffer.values[1:], last_value.unsqueeze(0)])     # (T-1, E) ++ (1, E) -> (T, E)
    buffer.next_values.copy_(torch.where(cut_at, final_values, following))  # (T, E)
    return next_obs, episodes


# --------------------------------------------------------------------------------------------------
# 3. Generalized Advantage Estimation
# --------------------------------------------------------------------------------------------------


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor,
                terminations: torch.Tensor, episode_ends: torch.Tensor, gamma: float,
                gae_lambda: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalized Advantage Estimation (Schulman et al. 2016) over a (T, E) rollout.

        δ_t = r_t + γ V(s_{t+1}) (1 − term_t) − V(s_t)
        A_t = δ_t + γλ (1 − end_t) A_{t+1},        A_T = 0
        R_t = A_t + V(s_t)                          (the value target, "returns")

    rewards, values: r_t and V(s_t). next_values[t]: V(s_{t+1}); where the episode was truncated at t
    (time limit), s_{t+1} is the episode's final observation (info["final_obs"]), not the next
    episode's first one, so a cut-off trajectory still bootstraps from the value of where it stopped;
    the value after the rollout's last step is V(obs_T) the same way. terminations[t] (1/True: the
    episode terminated at t) zeroes the bootstrap, so next_values there is ignored. episode_ends[t]
    (terminated or truncated at t) stops the recursion, so no advantage leaks across episodes.
    All inputs (T, E); bool masks are accepted. Returns (advantages, returns), both (T, E).
    """
    not_terminated = 1.0 - terminations.to(values.dtype)
    not_ended = 1.0 - episode_ends.to(values.dtype)
    advantages = torch.zeros_like(values)
    next_advantage = torch.zeros_like(values[0])
    for t in reversed(range(values.shape[0])):
        delta = rewards[t] + gamma * next_values[t] * not_terminated[t] - values[t]
        next_advantage = delta + gamma * gae_lambda * not_ended[t] * next_advantage
        advantages[t] = next_advantage
    return advantages, advantages + values


# --------------------------------------------------------------------------------------------------
# 4. Losses (each a mean over the minibatch; the update minimises their weighted sum)
# --------------------------------------------------------------------------------------------------


def policy_loss(new_logprob: torch.Tensor, old_logprob: torch.Tensor, advantages: torch.Tensor,
                clip_coef: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Clipped surrogate, negated: −E[min(ρ A, clip(ρ, 1−ε, 1+ε) A)] with ρ = π(a|s) / π_old(a|s).

    Also returns, without gradient, the approximate KL(π_old‖π) ≈ E[(ρ − 1) − log ρ] (Schulman's
    unbiased, non-negative estimator) and the fraction of samples where the clip was active.
    """
    log_ratio = new_logprob - old_logprob
    ratio = log_ratio.exp()
    surrogate = torch.min(ratio * advantages, torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef) * advantages)
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clipfrac = ((ratio - 1).abs() > clip_coef).float().mean()
    return -surrogate.mean(), approx_kl, clipfrac


def value_loss(new_values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor,
               clip_coef: float | None = None) -> torch.Tensor:
    """Squared error E[(V(s) − R)²] (the paper's L_V, as Stable-Baselines3 computes it).

    With clip_coef, the pessimistic clipped form of PPO2: E[max((V − R)², (V_old + clip(V − V_old, ±ε) − R)²)].
    """
    unclipped = (new_values - returns) ** 2
    if clip_coef is None:
        return unclipped.mean()
    clipped = old_values + torch.clamp(new_values - old_values, -clip_coef, clip_coef)
    return torch.max(unclipped, (clipped - returns) ** 2).mean()


def entropy(per_sample_entropy: torch.Tensor) -> torch.Tensor:
    """E[S[π](s)], the exploration bonus (the update subtracts c2 times it)."""
    return per_sample_entropy.mean()


def explained_variance(predicted: torch.Tensor, target: torch.Tensor) -> float:
    """1 − Var(target − predicted) / Var(target): 1 is a perfect value function, ≤ 0 no better than a constant."""
    var = target.var()
    return float("nan") if var == 0 else float(1 - (target - predicted).var() / var)


# --------------------------------------------------------------------------------------------------
# 5. The update
# --------------------------------------------------------------------------------------------------


NORM_ADV_SCOPES = ("minibatch", "batch")  # where update() normalises the advantages (with norm_adv)


def normalise(advantages: torch.Tensor) -> torch.Tensor:
    """Zero mean, unit std (the 1e-8 keeps a constant batch finite); a single sample is left as it is."""
    if len(advantages) < 2:
        return advantages
    return (advantages - advantages.mean()) / (advantages.std() + 1e-8)


def update(model: nn.Module, optimizer: torch.optim.Optimizer, batch: dict, *, update_epochs: int,
           minibatch_size: int, clip_coef: float, clip_vloss: bool, norm_adv: bool, ent_coef: float,
           vf_coef: float, max_grad_norm: float, target_kl: float | None = None,
           norm_adv_scope: str = "minibatch") -> dict:
    """Optimise the PPO loss on one rollout's batch (from RolloutBuffer.flatten).

    update_epochs passes over the batch, each in a fresh random order (global torch RNG) split into
    minibatches of minibatch_size (the last one smaller when it does not divide the batch). With
    norm_adv, advantages are normalised to zero mean, unit std: per minibatch (norm_adv_scope
    "minibatch", Stable-Baselines3's and CleanRL's way, the paper's) or once over the whole batch
    ("batch", Spinning Up's way: a minibatch keeps its advantages' offset from the batch's mean).
    Per minibatch: loss = policy_loss + vf_coef · value_loss − ent_coef · entropy; gradient clipped
    to a global norm of max_grad_norm; one Adam step. target_kl: stop the whole update, before
    stepping, at the first minibatch whose approximate KL exceeds it. Raises NonFiniteError on a
    NaN/inf loss, gradient norm or parameter (the optimizer step is skipped where the loss or gradient
    is bad).
    Returns the means over the minibatches stepped, plus explained_variance of the rollout's values.
    """
    if norm_adv_scope not in NORM_ADV_SCOPES:
        raise ValueError(f"norm_adv_scope must be one of {NORM_ADV_SCOPES}, got {norm_adv_scope!r}")
    n = batch["b_actions"].shape[0]  # the batch: T·E samples, b_ego (n, 6), b_others (n, M, 6), b_mask (n, M)
    advantages = batch["b_advantages"]  # (n,)
    if norm_adv and norm_adv_scope == "batch":
        advantages = normalise(advantages)
    params = [p for p in model.parameters() if p.requires_grad]
    totals = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clipfrac": 0.0}
    steps, stopped_early = 0, False
    for epoch in range(update_epochs):
        order = torch.randperm(n, device=batch["b_actions"].device)  # (n,): a fresh shuffle each epoch
        for start in range(0, n, minibatch_size):
            mb = order[start:start + minibatch_size]  # (B,) indices, B = minibatch_size (the last may be smaller)
            logits, new_values = model(batch["b_ego"][mb], batch["b_others"][mb], batch["b_mask"][mb])  # (B, A), (B,)
            new_logprob, per_sample_entropy = logprobs_and_entropy(logits, batch["b_actions"][mb])  # (B,), (B,)

            mb_advantages = advantages[mb]  # (B,)
            if norm_adv and norm_adv_scope == "minibatch":
                mb_advantages = normalise(mb_advantages)
            pg_loss, approx_kl, clipfrac = policy_loss(new_logprob, batch["b_logprobs"][mb], mb_advantages,
                                                       clip_coef)
            v_loss = value_loss(new_values, batch["b_values"][mb], batch["b_returns"][mb],
                                clip_coef if clip_vloss else None)
            ent = entropy(per_sample_entropy)
            loss = pg_loss + vf_coef * v_loss - ent_coef * ent  # scalars; minimising it maximises paper eq. 3

            if target_kl is not None and approx_kl > target_kl:  # before stepping: this minibatch is not used
                stopped_early = True
                break
            if not torch.isfinite(loss):
                raise NonFiniteError(f"the PPO loss is {loss.item()} (policy {pg_loss.item()}, "
                                     f"value {v_loss.item()}, entropy {ent.item()})")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = nn.utils.clip_grad_norm_(params, max_grad_norm)  # the norm before clipping, a scalar
            if not torch.isfinite(grad_norm):
                raise NonFiniteError(f"the gradient norm is {grad_norm.item()}")
            optimizer.step()

            steps += 1
            for key, value in (("policy_loss", pg_loss), ("value_loss", v_loss), ("entropy", ent),
                               ("approx_kl", approx_kl), ("clipfrac", clipfrac)):
                totals[key] += value.item()
        if stopped_early:
            break
    if not all(torch.isfinite(p).all() for p in params):
        raise NonFiniteError("a network parameter became NaN or infinite")

    stats = {k: v / max(steps, 1) for k, v in totals.items()}
    stats["explained_variance"] = explained_variance(batch["b_values"], batch["b_returns"])
    stats["minibatch_steps"] = steps
    stats["stopped_early"] = stopped_early
    return stats
