"""
The three baselines of the paper (§III-A), each behind DecisionPerceiver's interface, and the registry
of all four networks:

    model(ego (B, ego_dim), others (B, M, agent_dim), mask (B, M) bool or float {0, 1})
        -> logits (B, n_actions), value (B,)

- DeepSet (Hügle et al. 2019): shared per-vehicle encoder phi, sum over the present vehicles,
  set decoder rho, joined with a separate ego encoding.
- LFFDS (Schier et al. 2023): the same DeepSet whose phi starts with a learned Fourier feature
  layer sin(pi (W x + b)).
- EgoAttention (Leurent & Mercat 2019): the ego alone queries [ego; others] with 2 heads.

    model = build_model("deepset", n_actions=9)              # any of MODELS, the paper's sizes
    model = build_model("decision_perceiver", 9, hidden=64)  # sizes a model takes (MODEL_SIZES)

Layer sizes are the baselines' public configurations (the LFF-DS authors' code for DeepSet and
LFFDS, Leurent & Mercat's for Ego-attention). All models end in the same PolicyValueMLPs and use
the same initialisation, imported from perceiver.py, so a comparison isolates the encoder.
Shape names: B batch, M vehicles, F features per vehicle.
"""

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from perceiver import PolicyValueMLPs, DecisionPerceiver, init_orthogonal, mlp, presence, zero_absent


# -----------------------------------------------------------------------------
# DeepSet and LFFDS


@dataclass
class DeepSetConfig:
    n_actions: int = 9
    ego_dim: int = 6
    agent_dim: int = 6
    phi_widths: tuple = (128, 64, 256)  # per-vehicle encoder phi: F -> 128 -> 64 -> 256, ReLU after each
    rho_widths: tuple = (256, 256)      # set decoder rho: two Linear(256, 256)-ReLU
    ego_width: int = 64                 # ego encoder: Linear(ego_dim, 64)-ReLU
    hidden: int = 128                   # policy/value heads
    fourier: bool = False               # LFFDS: phi's first layer is a learned Fourier layer
    fourier_scale: float = 3.0          # LFFDS: W ~ N(0, std = scale / in_features)


class LearnedFourierFeatures(nn.Module):
    """y = sin(pi (W x + b)) with trainable W and b; no activation after it (Schier et al. 2023).

    W ~ N(0, std = scale / in_features), b ~ U(-1, 1). Deliberately not an nn.Linear, so the
    orthogonal initialisation, which walks nn.Linear modules, leaves this distribution intact.
    """

    def __init__(self, in_features: int, out_features: int, scale: float = 3.0):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(out_features, in_features) * (scale / in_features))
        self.bias = nn.Parameter(torch.empty(out_features).uniform_(-1.0, 1.0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sin(math.pi * F.linear(x, self.weight, self.bias))  # (..., in) -> (..., out)


class SetEncoder(nn.Module):
    """phi applied to every vehicle on its own, then the sum over present vehicles."""

    def __init__(self, config: DeepSetConfig):
        super().__init__()
        w = config.phi_widths
        if config.fourier:
            # LFFDS: Fourier layer (no activation) replaces phi's first Linear-ReLU
            self.phi = nn.Sequential(LearnedFourierFeatures(config.agent_dim, w[0], config.fourier_scale),
                                     mlp(w))
        else:
            self.phi = mlp((config.agent_dim,) + tuple(w))

    def forward(self, others: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        per_vehicle = self.phi(others)                                  # (B, M, F) -> (B, M, 256)
        per_vehicle = per_vehicle * present.unsqueeze(-1).to(per_vehicle.dtype)  # (B, M, 256) * (B, M, 1): absent -> 0
        return per_vehicle.sum(dim=1)  # (B, M, 256) -> (B, 256); sum pooling, an empty set sums to 0


class DeepSet(nn.Module):
    """DeepSet actor-critic: rho(sum_i phi(x_i)) joined with an ego encoding, then the heads."""

    def __init__(self, n_actions, ego_dim=6, agent_dim=6, hidden=128, **overrides):
        super().__init__()
        self.config = config = DeepSetConfig(n_actions, ego_dim, agent_dim, hidden=hidden, **overrides)
        self.set_encoder = SetEncoder(config)
        self.rho = mlp((config.phi_widths[-1],) + tuple(config.rho_widths))
        self.ego_encoder = mlp((ego_dim, config.ego_width))
        self.policy_value = PolicyValueMLPs(config.rho_widths[-1] + config.ego_width, n_actions, hidden)
        init_orthogonal(self, self.policy_value)  # skips LearnedFourierFeatures (not an nn.Linear)

    def forward(self, ego, others, mask):
        present = presence(mask)                                        # (B, M) bool
        pooled = self.set_encoder(zero_absent(others, present), present)  # (B, 256)
        features = torch.cat([self.rho(pooled), self.ego_encoder(ego)], dim=-1)  # (B, 256 + 64)
        return self.policy_value(features)


class LFFDS(DeepSet):
    """DeepSet with a learned Fourier feature first layer in phi (the ego gets no Fourier mapping)."""

    def __init__(self, n_actions, ego_dim=6, agent_dim=6, hidden=128, fourier_scale=3.0, **overrides):
        super().__init__(n_actions, ego_dim, agent_dim, hidden, fourier=True,
                         fourier_scale=fourier_scale, **overrides)


# -----------------------------------------------------------------------------
# Ego-attention


@dataclass
class EgoAttentionConfig:
    n_actions: int = 9
    ego_dim: int = 6
    agent_dim: int = 6
    embed_dim: int = 64  # ego and others encoders: Linear(F, 64)-ReLU-Linear(64, 64)-ReLU
    n_heads: int = 2     # 2 heads of width 32
    hidden: int = 128    # policy/value heads


class EgoAttention(nn.Module):
    """Ego-attention actor-critic (Leurent & Mercat 2019).

    The ego embedding alone forms the query; keys and values come from [ego; others], so the ego
    is always a present key and the softmax is never empty (no special case for an empty scene).
    Projections are bias-free; output = (W_o concat(heads) + ego_emb) / 2, then the heads.
    """

    def __init__(self, n_actions, ego_dim=6, agent_dim=6, embed_dim=64, n_heads=2, hidden=128):
        super().__init__()
        self.config = EgoAttentionConfig(n_actions, ego_dim, agent_dim, embed_dim, n_heads, hidden)
        if embed_dim % n_heads:
            raise ValueError(f"embed_dim must be a multiple of n_heads, got {embed_dim} and {n_heads}")
        self.ego_encoder = mlp((ego_dim, embed_dim, embed_dim))
        self.others_encoder = mlp((agent_dim, embed_dim, embed_dim))
        self.query = nn.Linear(embed_dim, embed_dim, bias=False)
        self.key = nn.Linear(embed_dim, embed_dim, bias=False)
        self.value = nn.Linear(embed_dim, embed_dim, bias=False)
        self.combine = nn.Linear(embed_dim, embed_dim, bias=False)  # W_o
        self.policy_value = PolicyValueMLPs(embed_dim, n_actions, hidden)
        init_orthogonal(self, self.policy_value)

    def attend(self, ego, others, mask):
        """Returns the attended ego feature (B, E) and the head-wise weights (B, h, 1 + M)."""
        B, M, _ = others.shape
        h, E = self.config.n_heads, self.config.embed_dim
        d = E // h
        present = presence(mask)                                        # (B, M) bool
        ego_emb = self.ego_encoder(ego)                                 # (B, E)
        others_emb = self.others_encoder(zero_absent(others, present))  # (B, M, E)
        everyone = torch.cat([ego_emb.unsqueeze(1), others_emb], dim=1)  # (B, 1 + M, E), ego first
        q = self.query(ego_emb).view(B, h, 1, d)                        # (B, E) -> (B, h, 1, d)
        k = self.key(everyone).view(B, 1 + M, h, d).transpose(1, 2)     # (B, 1+M, E) -> (B, h, 1+M, d)
        v = self.value(everyone).view(B, 1 + M, h, d).transpose(1, 2)   # (B, 1+M, E) -> (B, h, 1+M, d)
        scores = (q @ k.transpose(-2, -1)) / math.sqrt(d)               # (B, h, 1, 1+M)
        ego_and_present = torch.cat([present.new_ones(B, 1), present], dim=1)  # (B, 1 + M), ego always present
        scores = scores.masked_fill(~ego_and_present.view(B, 1, 1, 1 + M), float("-inf"))  # mask (B, 1, 1, 1+M)
        weights = scores.softmax(dim=-1)                                # (B, h, 1, 1+M), absent -> exactly 0
        heads_out = (weights @ v).transpose(1, 2).reshape(B, E)         # (B, h, 1, d) -> (B, 1, h, d) -> (B, E)
        attended = (self.combine(heads_out) + ego_emb) / 2              # (B, E), residual to the ego
        return attended, weights.squeeze(2)                             # (B, h, 1, 1+M) -> (B, h, 1+M)

    def forward(self, ego, others, mask):
        attended, _ = self.attend(ego, others, mask)
        return self.policy_value(attended)

    def attention_weights(self, ego, others, mask) -> torch.Tensor:
        """(B, M): the ego's attention to each other vehicle, averaged over heads. The ego's weight
        on itself is dropped, so a row sums to 1 minus that self-weight; exactly 0 on absent vehicles."""
        _, weights = self.attend(ego, others, mask)
        return weights.mean(dim=1)[:, 1:]  # (B, h, 1+M) -> (B, 1+M) -> (B, M), others only


# -----------------------------------------------------------------------------
# registry: name -> constructor, in the paper's table order; each runs with only n_actions given

MODELS = {
    "deepset": DeepSet,
    "lffds": LFFDS,
    "ego_attention": EgoAttention,
    "decision_perceiver": DecisionPerceiver,
}

# The size arguments each model takes (train.py's size flags); any left out keep the paper's value.
MODEL_SIZES = {
    "deepset": ("hidden",),
    "lffds": ("hidden",),
    "ego_attention": ("embed_dim", "n_heads", "hidden"),
    "decision_perceiver": ("n_latents", "latent_dim", "n_heads", "hidden"),
}
SIZE_NAMES = ("n_latents", "latent_dim", "n_heads", "hidden", "embed_dim")  # every size of any model


def build_model(name: str, n_actions: int, attention: str | None = None, **sizes) -> nn.Module:
    """The network `name` with n_actions policy outputs. `sizes` are size arguments (SIZE_NAMES); one
    given as None keeps the model's own default. attention: DecisionPerceiver's form of eq. 4 ("folded",
    its default, or "plain"). ValueError (one line) for an unknown name or a setting the model does not take."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; choose one of: {', '.join(MODELS)}")
    if attention is not None:
        if name != "decision_perceiver":
            raise ValueError(f"attention does not apply to {name} (only decision_perceiver has two forms)")
        sizes["attention"] = attention
    sizes = {k: v for k, v in sizes.items() if v is not None}
    unknown = [k for k in sizes if k not in MODEL_SIZES[name] and k != "attention"]
    if unknown:
        raise ValueError(f"{', '.join(unknown)} does not apply to {name} (its sizes: {', '.join(MODEL_SIZES[name])})")
    return MODELS[name](n_actions, **sizes)
