"""Consistency distillation: a few-step student that reproduces its teacher's 16-step DDIM samples
better than DDIM does with as few steps, and checkpoints that carry both samplers."""

import numpy as np
import pytest
import torch

from bridge.models.diffusion import DiffusionHead, HeadConfig
from bridge.training.distill import DistillConfig, default_timesteps, train_student

H, A, C = 8, 2, 4


def toy_batch(n, gen):
    """Chunks that are a ramp between two conditioning-given endpoints, in [-0.8, 0.8]."""
    cond = torch.rand(n, C, generator=gen) * 2 - 1
    u = torch.linspace(0, 1, H)[None, :, None]
    start, end = 0.8 * cond[:, None, :A], 0.8 * cond[:, None, A:]
    return start + u * (end - start), cond


def teacher(steps=1500, seed=0):
    torch.manual_seed(seed)
    head = DiffusionHead(A, H, C, HeadConfig(down_dims=[16, 32], step_embed_dim=8, n_groups=4))
    opt = torch.optim.AdamW(head.parameters(), lr=2e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        a0, cond = toy_batch(64, gen)
        loss = head.loss(a0, cond)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return head.eval()


def samples(head, cond, **sampler):
    head.set_sampler(**sampler)
    gens = [torch.Generator().manual_seed(1000 + i) for i in range(len(cond))]
    return head.sample(cond, gens)


@pytest.fixture(scope="module")
def distilled():
    head = teacher()
    ref_cond = toy_batch(128, torch.Generator().manual_seed(7))[1]
    ddim16 = samples(head, ref_cond, num_inference_steps=16)
    ddim = {n: samples(head, ref_cond, num_inference_steps=n) for n in (1, 2)}
    head.set_sampler(num_inference_steps=16)
    gen = torch.Generator().manual_seed(3)

    def batches():
        while True:
            a0, cond = toy_batch(64, gen)
            yield a0, cond, None

    report = train_student(head, batches(), DistillConfig(steps=1500, lr=1e-3), log=None)
    return head, ref_cond, ddim16, ddim, report


def test_few_student_steps_track_the_teacher_where_ddim_cannot(distilled):
    """Same initial noise: the teacher's 16-step DDIM sample is the target.  One student step lands
    within a tenth of one DDIM step's error (measured: 0.03 against 0.57), two at least as close
    as two DDIM steps (0.007 against 0.009)."""
    head, cond, ddim16, ddim, report = distilled
    assert head.sampler == "consistency" and head.evaluations == 2
    assert report["timesteps"] == default_timesteps(head) == [45, 21] and report["steps"] == 1500

    def err(x):
        return float((x - ddim16).pow(2).mean())

    cd1 = samples(head, cond, kind="consistency", consistency_timesteps=[45])
    cd2 = samples(head, cond, kind="consistency", consistency_timesteps=[45, 21])
    assert err(cd1) < 0.1 * err(ddim[1]), (err(cd1), err(ddim[1]))
    assert err(cd2) < err(ddim[2]), (err(cd2), err(ddim[2]))
    assert np.mean(report["loss"][-100:]) < np.mean(report["loss"][:100])
    # the teacher is untouched: DDIM from the same noise gives the same samples as before
    torch.testing.assert_close(samples(head, cond, kind="ddim", num_inference_steps=16), ddim16)


def test_the_student_travels_in_the_state_dict_and_the_sampler_in_the_config(distilled):
    head = distilled[0]
    head.set_sampler(kind="consistency")
    twin = DiffusionHead(A, H, C, head.cfg)
    assert twin.student is not None and twin.sampler == "consistency"
    twin.load_state_dict(head.state_dict())
    cond = distilled[1][:8]
    torch.testing.assert_close(samples(twin, cond, kind="consistency"), samples(head, cond, kind="consistency"))


def test_sampler_errors_name_the_problem():
    head = DiffusionHead(A, H, C, HeadConfig(down_dims=[16, 32], step_embed_dim=8, n_groups=4))
    with pytest.raises(ValueError, match="no distilled student"):
        head.set_sampler(kind="consistency", consistency_timesteps=[45])
    with pytest.raises(ValueError, match="decreasing order"):
        DiffusionHead(A, H, C, HeadConfig(down_dims=[16, 32], step_embed_dim=8, n_groups=4,
                                          consistency_timesteps=[10, 30]))
    with pytest.raises(ValueError, match="'ddim' or 'consistency'"):
        DiffusionHead(A, H, C, HeadConfig(down_dims=[16, 32], step_embed_dim=8, n_groups=4, sampler="lcm"))
