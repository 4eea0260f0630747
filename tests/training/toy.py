"""A toy regression module with a noisy loss (draws from the global torch RNG, like a diffusion loss)."""

import torch
from torch import nn
from torch.utils.data import Dataset


class NoisyRegressor(nn.Module):
    def __init__(self, d_in: int = 4, d_out: int = 2):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(d_in, 32), nn.GELU(), nn.Linear(32, d_out))
        self.frozen = nn.Linear(d_in, d_in)
        self.frozen.requires_grad_(False)

    def compute_loss(self, batch):
        x = self.frozen(batch["x"])
        noise = torch.randn_like(batch["y"]) * 0.1
        return ((self.net(x) - batch["y"] - noise) ** 2).mean()


class ToyData(Dataset):
    def __init__(self, n: int = 96, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, 4, generator=g)
        self.y = torch.stack([self.x[:, 0] * 2 - self.x[:, 1], self.x[:, 2] + 0.5 * torch.tanh(self.x[:, 3])], 1)

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"x": self.x[i], "y": self.y[i]}


def write_support_segments(path, n_episodes=6, T=80, seed=100, scene_dim=4, stiffness=(500.0,) * 3 + (20.0,) * 3,
                           damping=(40.0,) * 3 + (1.5,) * 3):
    """Teleop episodes cut to their contact phase, as support demos are (start pose = segment start)."""
    import numpy as np

    from bridge.data.replay_buffer import ReplayBuffer
    from bridge.data.synthetic import make_episode

    with ReplayBuffer.create(path, overwrite=True) as rb:
        for i in range(n_episodes):
            data, meta = make_episode(T, source="teleop", role="support", scene_dim=scene_dim, seed=seed + i,
                                      contact_start=0.5, stiffness=list(stiffness))
            start = int(np.argmax(data["support_label"] > 0))
            seg = {k: v[start:] for k, v in data.items()}
            seg["timestamp"] = seg["timestamp"] - seg["timestamp"][0]
            meta.damping = list(damping)
            rb.add_episode(seg, meta)
    return path
