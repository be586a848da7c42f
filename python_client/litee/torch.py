"""Litee+: an inverse-dynamics head on the critic's embedding (needs torch).

The head (section 3.3 of "The Critic as an Explorer") projects the critic's
embedding phi with a linear map W_u (d -> d~), then a small net v predicts
the action taken between two consecutive states from
[W_u phi(s_t), W_u phi(s_t+1)]. Its loss, added to the agent's, shapes the
critic's embedding; the bonus is computed on W_u phi(s_t+1) instead of phi.

    head = InverseDynamicsHead.for_space(64, env.single_action_space)
    loss = agent_loss + head.loss(phi_t, phi_next, actions)
    envs = VectorLiteeBonus(envs, critic_embedding, bonus, head=head)
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

DEFAULT_PROJECTION = 256


class InverseDynamicsHead(nn.Module):
    """W_u (a bias-free linear projection) and v (a one-hidden-layer net).

    Args:
        embedding_dim: d, the length of the critic's embedding.
        num_actions: for discrete actions, how many there are (cross-entropy loss).
        action_dim: for continuous actions, their length (squared-error loss,
            the Gaussian log-likelihood with a fixed variance, up to constants).
        projection_dim: d~, the length of W_u phi and of the bonus embedding;
            default min(256, d).
        hidden_dim: width of v's hidden layer.

    Exactly one of `num_actions` and `action_dim` is given.
    """

    def __init__(
        self,
        embedding_dim: int,
        *,
        num_actions: int | None = None,
        action_dim: int | None = None,
        projection_dim: int | None = None,
        hidden_dim: int = 64,
    ) -> None:
        super().__init__()
        if (num_actions is None) == (action_dim is None):
            raise ValueError("give exactly one of num_actions (discrete) or action_dim (continuous)")
        self.discrete = num_actions is not None
        self.projection_dim = projection_dim or min(DEFAULT_PROJECTION, embedding_dim)
        outputs = num_actions if self.discrete else action_dim
        self.projection = nn.Linear(embedding_dim, self.projection_dim, bias=False)
        self.predictor = nn.Sequential(
            nn.Linear(2 * self.projection_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, outputs)
        )

    @classmethod
    def for_space(cls, embedding_dim: int, action_space: Any, **kwargs: Any) -> InverseDynamicsHead:
        """A head for a gymnasium `Discrete` or `Box` action space."""
        if hasattr(action_space, "n"):
            return cls(embedding_dim, num_actions=int(action_space.n), **kwargs)
        return cls(embedding_dim, action_dim=int(np.prod(action_space.shape)), **kwargs)

    def project(self, phi: torch.Tensor) -> torch.Tensor:
        """W_u phi: the embedding Litee+ feeds to the bonus."""
        return self.projection(phi)

    def forward(self, phi_t: torch.Tensor, phi_next: torch.Tensor) -> torch.Tensor:
        """Action logits (discrete) or predicted actions (continuous)."""
        return self.predictor(torch.cat([self.project(phi_t), self.project(phi_next)], dim=-1))

    def loss(self, phi_t: torch.Tensor, phi_next: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The mean inverse-dynamics loss of a batch, to add to the agent's loss."""
        prediction = self(phi_t, phi_next)
        if self.discrete:
            return F.cross_entropy(prediction, actions.long().reshape(-1))
        return F.mse_loss(prediction, actions.reshape(prediction.shape).to(prediction.dtype))

    def bonus_embedding(self, phi: Any) -> np.ndarray:
        """W_u phi as a numpy array, without gradients: what the wrappers send."""
        weight = self.projection.weight
        with torch.no_grad():
            phi = torch.as_tensor(phi, dtype=weight.dtype, device=weight.device)
            return self.project(phi).cpu().numpy()

    def num_parameters(self) -> int:
        """How many parameters the head adds to the agent."""
        return sum(p.numel() for p in self.parameters())
