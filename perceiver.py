"""
DecisionPerceiver: a Perceiver-style actor-critic network for high-level driving decisions.

Paper: "Learning High-Level Decision Making with an Interaction-Aware Attention-Based Network in
Autonomous Driving". Section numbers below refer to it: §II-B is the network, §III-A gives its sizes.

    others (B, M, F) --AgentEncoder--> tokens (B, M, D)          keys and values
    latents (N, D), tiled over the batch                         queries
    LatentCrossAttention: softmax(Q K^T / sqrt(d)) V             (B, N, D), cost O(N * M)
    flatten (B, N * D) ++ ego (B, F_ego) --PolicyValueMLPs--> logits (B, n_actions), value (B,)

Shape names used in the comments: B batch, M agents (vehicles other than the ego, padded),
F agent features, N latents, D latent width, h attention heads, d = D / h head width. ("heads" in
this file means attention heads; the policy and value networks at the end are `PolicyValueMLPs`.)

This file also holds the pieces every model of the project shares (baselines.py imports them):
`model_inputs` (the env's observation as the models' three tensors), `presence` (mask handling),
`PolicyValueMLPs` (one policy MLP and one value MLP) and `init_orthogonal` (the PPO initialisation).
"""

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


# -----------------------------------------------------------------------------
# shared pieces: inputs, mask handling, the policy and value MLPs, initialisation

OBS_KEYS = ("ego", "others", "mask")  # the env's Dict observation, in the order every model takes it


def model_inputs(obs: dict, device="cpu") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A batch of observations {"ego" (B, 6), "others" (B, M, 6), "mask" (B, M)} (numpy or torch)
    -> the models' (ego, others, mask) float32 tensors on `device`."""
    return tuple(torch.as_tensor(obs[k], dtype=torch.float32, device=device) for k in OBS_KEYS)


def presence(mask: torch.Tensor) -> torch.Tensor:
    """(B, M) bool, True where a vehicle is present. Accepts a bool mask or a float {0, 1} mask."""
    if mask.dtype == torch.bool:
        return mask
    return mask > 0.5


def zero_absent(others: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """Zero the feature rows of absent vehicles, so that whatever a caller left there (garbage,
    inf, NaN) never reaches the network. masked_fill passes no gradient to the filled rows."""
    return others.masked_fill(~present.unsqueeze(-1), 0.0)  # (B, M, F), mask (B, M) -> (B, M, 1)


def mlp(widths, final_activation=True) -> nn.Sequential:
    """Linear-ReLU stack through the given widths, e.g. (6, 128, 64) -> Linear(6,128) ReLU Linear(128,64) ReLU."""
    layers = []
    for i, (n_in, n_out) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(n_in, n_out))
        if final_activation or i < len(widths) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class PolicyValueMLPs(nn.Module):
    """Two separate MLPs on the same features: policy logits and state value (paper §II-B:
    "separate network heads regress the value function and the policy"; §III-A: 128 units, ReLU).
    Every model of the project ends in one of these, so comparisons isolate the encoder."""

    def __init__(self, in_features: int, n_actions: int, hidden: int = 128, n_layers: int = 2):
        super().__init__()
        widths = (in_features,) + (hidden,) * n_layers
        self.policy = mlp(widths)                    # (B, in) -> (B, hidden)
        self.policy_out = nn.Linear(hidden, n_actions)
        self.value = mlp(widths)                     # (B, in) -> (B, hidden)
        self.value_out = nn.Linear(hidden, 1)

    def forward(self, features: torch.Tensor):
        logits = self.policy_out(self.policy(features))          # (B, n_actions)
        value = self.value_out(self.value(features)).squeeze(-1)  # (B, 1) -> (B,)
        return logits, value


def init_orthogonal(model: nn.Module, heads: PolicyValueMLPs) -> None:
    """PPO's usual initialisation: orthogonal weights and zero biases, gain sqrt(2) for hidden
    layers, 0.01 for the policy output (near-uniform first policy), 1.0 for the value output.

    Touches nn.Linear modules (this includes nn.MultiheadAttention.out_proj) and the packed
    q/k/v projection of nn.MultiheadAttention, block by block. Everything else keeps its own
    initialisation: the latents' U[0, 1], the learned Fourier layer of LFFDS (not an nn.Linear,
    precisely so that this loop cannot overwrite it), LayerNorm's (1, 0).
    """
    for module in model.modules():
        if isinstance(module, nn.Linear):
            nn.init.orthogonal_(module.weight, gain=math.sqrt(2))
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.MultiheadAttention) and module.in_proj_weight is not None:
            for block in module.in_proj_weight.data.chunk(3, dim=0):  # W_q, W_k, W_v, each (D, D)
                nn.init.orthogonal_(block, gain=math.sqrt(2))
            if module.in_proj_bias is not None:
                nn.init.zeros_(module.in_proj_bias)
    nn.init.orthogonal_(heads.policy_out.weight, gain=0.01)
    nn.init.orthogonal_(heads.value_out.weight, gain=1.0)


# -----------------------------------------------------------------------------
# DecisionPerceiver


@dataclass
class PerceiverConfig:
    n_actions: int = 9
    ego_dim: int = 6      # x_ego = [x, y, vx, vy, cos, sin] (paper §II-D)
    agent_dim: int = 6    # x_dyn = [dx, dy, dvx, dvy, cos dθ, sin dθ]
    n_latents: int = 4    # N: feature granularity (paper §II-B), (N, D) = (4, 128) in §III-A
    latent_dim: int = 128  # D
    n_heads: int = 4      # §III-A: 4 heads, 128x128 projections
    hidden: int = 128     # width of the agent MLP and of the policy/value MLPs (§III-A)
    attention: str = "folded"  # how eq. 4 is computed (LatentCrossAttention.form): "folded" or "plain"


ATTENTION_FORMS = ("folded", "plain")


class AgentEncoder(nn.Module):
    """Per-agent MLP followed by LayerNorm; its output gives the keys and values
    (paper §II-B: "encoded using an MLP followed by Layer Normalization")."""

    def __init__(self, config: PerceiverConfig):
        super().__init__()
        self.mlp = mlp((config.agent_dim, config.hidden, config.latent_dim), final_activation=False)
        self.norm = nn.LayerNorm(config.latent_dim)

    def forward(self, others: torch.Tensor) -> torch.Tensor:
        return self.norm(self.mlp(others))  # (B, M, F) -> (B, M, D), each agent on its own


class LatentCrossAttention(nn.Module):
    """N learned latent queries attend over the M agent tokens (paper §II-B, Vaswani et al.'s attention):

        per head h:  A_h = softmax(Q_h K_h^T / sqrt(d)),   head_h = A_h V_h
        Q_h = L W_q,h^T + b_q,h (the latents L, (N, D)),  K_h = X W_k,h^T + b_k,h,  V_h = X W_v,h^T + b_v,h
        output = concat_h(head_h) W_o^T + b_o                                (B, N, D), cost O(N * M)

    with d = D / h the head width and X the tokens (M, D). The parameters are those of one
    nn.MultiheadAttention (paper §III-A: 4 heads, 128x128 projections W_q, W_k, W_v, W_o with biases).
    `plain` computes the formula as written; `folded` computes the same numbers in a cheaper order,
    derived in its docstring, and is what `forward` runs unless `form` says "plain". test_all.py checks
    both against each other and against nn.MultiheadAttention's own forward.

    Absent agents are masked out of the softmax. A sample with no agent present (or M = 0) would
    leave a softmax over an empty set, which is 0/0 = NaN in the forward and in the backward pass.
    Choice made here: such a sample gets an exact zero attention output (the empty weighted sum,
    like DeepSet's empty sum), and its weights are all zero. To compute that without ever producing
    a NaN, its padding slots (zeroed inputs, so finite identical tokens) are unmasked for the
    softmax and the result is multiplied by 0. Samples with at least one agent are untouched:
    exactly the paper's attention over the present agents, no extra "null" key that would take
    part of the attention mass. So the order of the agents and any number of extra absent rows
    leave every output unchanged.
    """

    def __init__(self, config: PerceiverConfig):
        super().__init__()
        if config.attention not in ATTENTION_FORMS:
            raise ValueError(f"unknown attention form {config.attention!r}; choose one of: {', '.join(ATTENTION_FORMS)}")
        # Which of the two methods below forward runs (train.py --attention, recorded in args.json):
        # "plain" computes eq. 4 as it reads, for reading and stepping through; "folded", the default, the
        # same softmax(QK^T/sqrt(d))V in another order, equal up to float rounding (test_all.py holds them
        # within 1e-5 of each other and of nn.MultiheadAttention). Chosen as the default for speed: a PPO
        # minibatch step 1.6x as fast (bench/results/attention.json), a whole training run 1.12x (median of
        # 3 alternating rounds, roundabout, paper settings: bench/results/attention_train.json). Its price
        # is exactness against eq. 4 as written: rounding differs in the last bits, a greedy or sampled
        # action can flip, and runs of the two forms drift apart (weights 7e-2 apart after 4 updates).
        self.form = config.attention
        # paper §III-A: latents of size (N, D) = (4, 128) initialised from U[0, 1]
        self.latents = nn.Parameter(torch.rand(config.n_latents, config.latent_dim))
        # one multi-head attention with 4 heads and (D, D) projections for Q, K, V and the output. It only
        # holds the parameters (in_proj_weight = [W_q; W_k; W_v], in_proj_bias, out_proj): plain and folded
        # compute with them, and its own forward is never called (test_all.py checks both against it)
        self.attn = nn.MultiheadAttention(config.latent_dim, config.n_heads, batch_first=True)

    def forward(self, tokens: torch.Tensor, present: torch.Tensor, need_weights: bool = False):
        """tokens (B, M, D), present (B, M) bool -> (B, N, D) and, with need_weights, each latent's
        weights over the agents averaged over heads, (B, N, M); else None."""
        # `form` picks the computation (see above): plain and folded give the same result
        attention = {"plain": self.plain, "folded": self.folded}[self.form]
        B, n_agents, D = tokens.shape
        if n_agents == 0:  # an empty set behaves exactly like one absent slot
            tokens = tokens.new_zeros(B, 1, D)          # (B, 1, D)
            present = present.new_zeros(B, 1)           # (B, 1)
        any_present = present.any(dim=1)                # (B,)
        ignore = ~present & any_present.unsqueeze(1)    # (B, M); nobody present: ignore nobody, zero below
        out, weights = attention(tokens, ignore, need_weights)
        keep = any_present.to(out.dtype).view(B, 1, 1)  # (B,) -> (B, 1, 1)
        out = out * keep                                # zero where nobody is present
        if not need_weights:
            return out, None
        return out, (weights * keep)[:, :, :n_agents]   # exactly 0 on absent agents

    def plain(self, tokens: torch.Tensor, ignore: torch.Tensor, need_weights: bool):
        """softmax(Q K^T / sqrt(d)) V per head, as the formula reads: every agent projected to a key and a value."""
        B, M, D = tokens.shape
        N, h = self.latents.shape[0], self.attn.num_heads
        d = D // h
        w_q, w_k, w_v = self.attn.in_proj_weight.chunk(3)  # each (D, D); rows h*d:(h+1)*d belong to head h
        b_q, b_k, b_v = self.attn.in_proj_bias.chunk(3)
        queries = F.linear(self.latents, w_q, b_q).view(N, h, d).transpose(0, 1)  # (N, D) -> (h, N, d)
        keys = F.linear(tokens, w_k, b_k).view(B, M, h, d).transpose(1, 2)        # (B, M, D) -> (B, h, M, d)
        values = F.linear(tokens, w_v, b_v).view(B, M, h, d).transpose(1, 2)      # (B, M, D) -> (B, h, M, d)
        scores = queries @ keys.transpose(-2, -1) / math.sqrt(d)    # (h, N, d) @ (B, h, d, M) -> (B, h, N, M)
        scores = scores.masked_fill(ignore.view(B, 1, 1, M), float("-inf"))  # mask (B, 1, 1, M)
        weights = scores.softmax(dim=-1)                            # (B, h, N, M), sums to 1 over M
        per_head = weights @ values                                 # (B, h, N, M) @ (B, h, M, d) -> (B, h, N, d)
        per_head = per_head.transpose(1, 2).reshape(B, N, D)        # heads concatenated: (B, N, D)
        out = self.attn.out_proj(per_head)                          # (B, N, D)
        return out, (weights.mean(dim=1) if need_weights else None)  # (B, h, N, M) -> (B, N, M), head mean

    def folded(self, tokens: torch.Tensor, ignore: torch.Tensor, need_weights: bool):
        """The same attention as `plain`, in a cheaper order (bench/bench_attention.py times both).

        The scores per head: Q_h K_h^T = Q_h (X W_k,h^T + b_k,h)^T = (Q_h W_k,h) X^T + (Q_h b_k,h) 1^T.
        The last term is the same for every agent, so the softmax over agents cancels it: the scores are
        the tokens against N·h "folded queries" Q_h W_k,h (each of width D), which depend on the
        parameters only. And since each row of the softmax weights A_h sums to 1,

            A_h V_h = A_h (X W_v,h^T + 1 b_v,h^T) = (A_h X) W_v,h^T + b_v,h

        so the tokens are pooled first and projected after: N·h vectors instead of M. Per sample this
        costs O(M·D·N·h) instead of the O(M·D²) of projecting every agent to keys and values, and it is
        still linear in M. b_k gets no gradient here, which is its true gradient (the softmax cancels it).
        """
        B, M, D = tokens.shape
        N, h = self.latents.shape[0], self.attn.num_heads
        d = D // h
        w_q, w_k, w_v = self.attn.in_proj_weight.chunk(3)  # each (D, D); rows h*d:(h+1)*d belong to head h
        b_q, _, b_v = self.attn.in_proj_bias.chunk(3)      # b_k cancels in the softmax (see above)

        # folded queries, in the batch-free parameter space
        queries = F.linear(self.latents, w_q, b_q)                   # (N, D)
        queries = queries.view(N, h, d).transpose(0, 1)               # (h, N, d)
        folded = torch.bmm(queries, w_k.view(h, d, D))                # (h, N, d) @ (h, d, D) -> (h, N, D): Q_h W_k,h
        folded = folded.transpose(0, 1).reshape(N * h, D) / math.sqrt(d)  # (N*h, D), latent-major

        # scores of every agent for every (latent, head), softmax over the agents
        scores = tokens @ folded.t()                                  # (B, M, D) @ (D, N*h) -> (B, M, N*h)
        scores = scores.masked_fill(ignore.unsqueeze(-1), float("-inf"))  # mask (B, M, 1)
        weights = scores.softmax(dim=1)                               # (B, M, N*h), sums to 1 over M

        # pool the tokens, then project them per head with W_v,h
        pooled = weights.transpose(1, 2) @ tokens                     # (B, N*h, M) @ (B, M, D) -> (B, N*h, D)
        pooled = pooled.view(B, N, h, D).permute(2, 0, 1, 3)          # (h, B, N, D), a view
        pooled = pooled.reshape(h, B * N, D)                          # (h, B*N, D), still a view
        per_head = pooled @ w_v.view(h, d, D).transpose(1, 2)         # (h, B*N, D) @ (h, D, d) -> (h, B*N, d)
        per_head = per_head.view(h, B, N, d).permute(1, 2, 0, 3)      # (B, N, h, d)
        per_head = per_head.reshape(B, N, D) + b_v                    # heads concatenated: (B, N, D)
        out = self.attn.out_proj(per_head)                            # (B, N, D)
        if not need_weights:
            return out, None
        return out, weights.view(B, M, N, h).mean(dim=-1).transpose(1, 2)  # (B, M, N, h) -> (B, N, M), head mean


class DecisionPerceiver(nn.Module):
    """Actor-critic DecisionPerceiver (paper §II-B, sizes of §III-A).

    forward(ego (B, ego_dim), others (B, M, agent_dim), mask (B, M) bool or float {0, 1})
        -> logits (B, n_actions), value (B,)
    """

    def __init__(self, n_actions, ego_dim=6, agent_dim=6, n_latents=4, latent_dim=128, n_heads=4,
                 hidden=128, attention="folded"):
        super().__init__()
        if latent_dim % n_heads:
            raise ValueError(f"latent_dim must be a multiple of n_heads, got {latent_dim} and {n_heads}")
        self.config = config = PerceiverConfig(n_actions, ego_dim, agent_dim, n_latents, latent_dim,
                                               n_heads, hidden, attention)
        self.encoder = AgentEncoder(config)
        self.cross_attn = LatentCrossAttention(config)
        # paper §II-B: no pooling anywhere; the N latent outputs are flattened, then joined with the ego
        self.policy_value = PolicyValueMLPs(n_latents * latent_dim + ego_dim, n_actions, hidden)
        init_orthogonal(self, self.policy_value)  # leaves the latents' U[0, 1] alone

    def encode(self, ego, others, mask, need_weights=False):
        present = presence(mask)                          # (B, M) bool
        tokens = self.encoder(zero_absent(others, present))  # (B, M, F) -> (B, M, D)
        attended, weights = self.cross_attn(tokens, present, need_weights)  # (B, N, D): the latents' outputs
        # Ego fusion as paper §III-A describes it: the flattened latent outputs and the raw ego state are
        # concatenated and fed to the two heads. (§II-B speaks of fusing the ego "through an additional MLP
        # layer"; here that layer is the first layer of each head, no separate ego MLP. §III-A says the
        # attention "scores" are concatenated; these are the attention outputs. No residual, feed-forward
        # or LayerNorm on the latents, unlike Perceiver IO: the paper names none. docs/design.md.)
        features = torch.cat([attended.flatten(1), ego], dim=-1)  # (B, N, D) -> (B, N*D + ego_dim)
        return features, weights

    def forward(self, ego, others, mask):
        features, _ = self.encode(ego, others, mask)
        return self.policy_value(features)

    def attention_weights(self, ego, others, mask) -> torch.Tensor:
        """(B, n_latents, M): each latent's softmax weights over the agents, averaged over heads.
        Exactly 0 on absent agents; a row sums to 1 when at least one agent is present, else all 0."""
        _, weights = self.encode(ego, others, mask, need_weights=True)
        return weights
