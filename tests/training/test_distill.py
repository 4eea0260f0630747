"""Few-step distillation: a student that reproduces its teacher's 16-step DDIM samples better than
DDIM does with as few steps, the target that is the teacher's own eta-0 sample, and checkpoints that
carry both samplers."""

import copy

import numpy as np
import pytest
import torch

from bridge.errors import ConfigError
from bridge.models.diffusion import DiffusionHead, HeadConfig
from bridge.training.distill import DistillConfig, default_timesteps, teacher_endpoint, train_student

H, A, C = 8, 2, 4


def toy_batch(n, gen):
    """Chunks that are a ramp between two conditioning-given endpoints, in [-0.8, 0.8]."""
    cond = torch.rand(n, C, generator=gen) * 2 - 1
    u = torch.linspace(0, 1, H)[None, :, None]
    start, end = 0.8 * cond[:, None, :A], 0.8 * cond[:, None, A:]
    return start + u * (end - start), cond


def toy_stream(seed):
    """Endless batches of 64 toy chunks, as (chunk, conditioning, pad mask)."""
    gen = torch.Generator().manual_seed(seed)
    while True:
        a0, cond = toy_batch(64, gen)
        yield a0, cond, None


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
def trained_teacher():
    return teacher()


def distil(head, method: str, steps: int):
    ref_cond = toy_batch(128, torch.Generator().manual_seed(7))[1]
    ddim16 = samples(head, ref_cond, num_inference_steps=16)
    ddim = {n: samples(head, ref_cond, num_inference_steps=n) for n in (1, 2)}
    head.set_sampler(num_inference_steps=16)
    gen = torch.Generator().manual_seed(3)

    def batches():
        while True:
            a0, cond = toy_batch(64, gen)
            yield a0, cond, None

    report = train_student(head, batches(), DistillConfig(steps=steps, lr=1e-3, method=method), log=None)
    return head, ref_cond, ddim16, ddim, report


@pytest.fixture(scope="module")
def distilled(trained_teacher):
    return distil(copy.deepcopy(trained_teacher), "direct", 400)


def err_to(ref):
    return lambda x: float((x - ref).pow(2).mean())


def test_few_student_steps_track_the_teacher_where_ddim_cannot(distilled):
    """Same initial noise: the teacher's 16-step (eta 0) DDIM sample is the target.  The direct
    student's one step lands within a hundredth of one DDIM step's error (measured: 0.0008 against
    0.57), its two steps closer than two DDIM steps (0.002 against 0.009)."""
    head, cond, ddim16, ddim, report = distilled
    assert head.sampler == "consistency" and head.evaluations == 2 and head.cfg.student_prediction == "sample"
    assert report["timesteps"] == default_timesteps(head) == [45, 21] and report["steps"] == 400
    err = err_to(ddim16)
    cd1 = samples(head, cond, kind="consistency", consistency_timesteps=[45])
    cd2 = samples(head, cond, kind="consistency", consistency_timesteps=[45, 21])
    assert err(cd1) < 0.01 * err(ddim[1]), (err(cd1), err(ddim[1]))
    assert err(cd2) < err(ddim[2]), (err(cd2), err(ddim[2]))
    assert np.mean(report["loss"][-50:]) < 0.1 * np.mean(report["loss"][:50])
    # the teacher is untouched: DDIM from the same noise gives the same samples as before
    torch.testing.assert_close(samples(head, cond, kind="ddim", num_inference_steps=16), ddim16)


def test_the_bootstrapped_consistency_method_also_beats_one_ddim_step(trained_teacher):
    """One teacher step per sample, the rest bootstrapped through the EMA student: less exact than
    the direct method at equal steps (measured: 0.025 at 600 steps) but a tenth of one DDIM
    step's error."""
    head, cond, ddim16, ddim, report = distil(copy.deepcopy(trained_teacher), "consistency", 600)
    assert report["method"] == "consistency"
    err = err_to(ddim16)
    cd1 = samples(head, cond, kind="consistency", consistency_timesteps=[45])
    assert err(cd1) < 0.1 * err(ddim[1]), (err(cd1), err(ddim[1]))


def test_the_direct_target_is_the_teachers_own_eta0_sample(trained_teacher):
    """teacher_endpoint from pure noise is what the head's DDIM sampler (eta 0) returns from the
    same noise; rows that enter the grid later continue the same path."""
    head = copy.deepcopy(trained_teacher)
    head.set_sampler(num_inference_steps=16, eta=0.0)
    cond = toy_batch(16, torch.Generator().manual_seed(11))[1]
    gens = [torch.Generator().manual_seed(500 + i) for i in range(16)]
    ref = head.sample(cond, gens)
    noise = torch.cat([torch.randn((1, H, A), generator=torch.Generator().manual_seed(500 + i)) for i in range(16)])
    torch.testing.assert_close(teacher_endpoint(head, noise, torch.zeros(16, dtype=torch.long), cond), ref,
                               atol=1e-4, rtol=0)
    # half the rows enter at grid index 8 from the first half's own state there
    g = head.sample_scheduler.timesteps
    x = noise.clone()
    for k in range(8):
        x = head.sample_scheduler.step(head.unet(x, g[k], cond).float(), g[k], x, eta=0.0).prev_sample
    mixed = torch.cat([noise[:8], x[8:]])
    start = torch.tensor([0] * 8 + [8] * 8)
    torch.testing.assert_close(teacher_endpoint(head, mixed, start, cond), ref, atol=1e-4, rtol=0)
    # the teacher's sampler is unchanged by all this
    torch.testing.assert_close(head.sample(cond, [torch.Generator().manual_seed(500 + i) for i in range(16)]), ref)


def test_the_stochastic_teacher_step_is_its_samplers_eta1_step(trained_teacher):
    """teacher_step at eta 1 with given noise is diffusers' DDIM step at eta 1 with that noise."""
    from bridge.training.distill import teacher_step

    head = copy.deepcopy(trained_teacher)
    head.set_sampler(num_inference_steps=16)
    cond = toy_batch(8, torch.Generator().manual_seed(2))[1]
    gen = torch.Generator().manual_seed(4)
    x, z = torch.randn((8, H, A), generator=gen), torch.randn((8, H, A), generator=gen)
    g = head.sample_scheduler.timesteps
    for k in (0, 7, 15):
        t = g[k].expand(8)
        s = g[k + 1].expand(8) if k + 1 < len(g) else torch.full_like(t, -1)
        got, _ = teacher_step(head, x, t, s, cond, eta=1.0, noise=z)
        want = head.sample_scheduler.step(head.unet(x, g[k], cond).float(), g[k], x, eta=1.0,
                                          variance_noise=z).prev_sample
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


def test_a_fixed_set_of_teacher_pairs_trains_the_student_without_running_the_teacher_again(trained_teacher,
                                                                                           monkeypatch):
    """With ``pairs`` the teacher runs only while the set is made (16 evaluations per path from
    noise, fewer from timestep 21); the student then trains on those pairs alone and tracks the
    teacher about as well as on fresh paths (one step's error from the 16-step DDIM sample,
    measured: 0.0010 on 2048 pairs, 0.0008 on fresh paths, 0.57 for one DDIM step)."""
    head = copy.deepcopy(trained_teacher)
    ref_cond = toy_batch(128, torch.Generator().manual_seed(7))[1]
    ddim16 = samples(head, ref_cond, num_inference_steps=16)
    ddim1 = samples(head, ref_cond, num_inference_steps=1)
    head.set_sampler(num_inference_steps=16)
    from bridge.training import distill as D

    calls, step = [], D.teacher_step
    monkeypatch.setattr(D, "teacher_step", lambda *a, **kw: calls.append(1) or step(*a, **kw))
    gen = torch.Generator().manual_seed(3)
    drawn = []

    def batches():
        while True:
            a0, cond = toy_batch(64, gen)
            drawn.append(1)
            yield a0, cond, None

    log = []
    report = train_student(head, batches(), DistillConfig(steps=400, lr=1e-3, pairs=2048), log=log.append)
    assert len(drawn) == 2048 // 64 and report["pairs"] == 2048 and report["steps"] == 400
    # every teacher step was taken while making the pairs: at most the grid's 16 per batch drawn
    assert len(drawn) < len(calls) <= 16 * len(drawn)
    assert any("2048/2048 teacher pairs" in m for m in log)
    err = err_to(ddim16)
    cd1 = samples(head, ref_cond, kind="consistency", consistency_timesteps=[45])
    assert err(cd1) < 0.01 * err(ddim1), (err(cd1), err(ddim1))
    with pytest.raises(ConfigError, match="direct method only"):
        train_student(copy.deepcopy(trained_teacher), batches(), DistillConfig(steps=1, method="consistency",
                                                                               pairs=64), log=None)


def test_prefix_weighting_spends_the_students_fit_on_the_executed_steps(trained_teacher, monkeypatch):
    """At equal steps, the loss weighted towards the chunk's first steps brings them closer to the
    teacher than the uniform loss does (measured: 0.0017 against 0.0042 on the first two steps),
    and the weights enter the loss as stated."""
    from bridge.training.distill import _masked_mse, step_weights

    w = step_weights(H, 2, 0.25)
    torch.testing.assert_close(w, torch.tensor([1.0, 1.0] + [0.25] * (H - 2)))
    assert step_weights(H, 0, 0.25) is None
    pred, target = torch.zeros(3, H, A), torch.ones(3, H, A)
    target[:, 2:] = 3.0  # error 1 on the prefix, 9 on the tail
    want = (2 * 1 + 6 * 0.25 * 9) / (2 + 6 * 0.25)
    torch.testing.assert_close(_masked_mse(pred, target, None, w), torch.tensor(want))
    pad = torch.zeros(3, H, dtype=torch.bool)
    pad[:, 4:] = True
    torch.testing.assert_close(_masked_mse(pred, target, pad, w), torch.tensor((2 * 1 + 2 * 0.25 * 9) / (2 + 2 * 0.25)))

    ref_cond = toy_batch(128, torch.Generator().manual_seed(7))[1]
    prefix_err = {}
    for name, cfg in (("uniform", {}), ("prefix", {"prefix_steps": 2, "tail_weight": 0.05})):
        head = copy.deepcopy(trained_teacher)
        ddim16 = samples(head, ref_cond, num_inference_steps=16)
        head.set_sampler(num_inference_steps=16)
        train_student(head, toy_stream(3), DistillConfig(steps=150, lr=1e-3, timesteps=(45,), **cfg), log=None)
        cd1 = samples(head, ref_cond, kind="consistency", consistency_timesteps=[45])
        prefix_err[name] = float((cd1 - ddim16)[:, :2].pow(2).mean())
    assert prefix_err["prefix"] < prefix_err["uniform"], prefix_err
    with pytest.raises(ConfigError, match="prefix steps"):
        train_student(copy.deepcopy(trained_teacher), toy_stream(3), DistillConfig(steps=1, prefix_steps=H + 1),
                      log=None)
    # the weights reach the loss on precomputed pairs too
    from bridge.training import distill as D

    seen, mse = [], D._masked_mse
    monkeypatch.setattr(D, "_masked_mse", lambda p, t, pad, w=None: seen.append(w) or mse(p, t, pad, w))
    train_student(copy.deepcopy(trained_teacher), toy_stream(4),
                  DistillConfig(steps=2, pairs=64, prefix_steps=2, tail_weight=0.25, timesteps=(45,)), log=None)
    assert len(seen) == 2 and all(torch.equal(w, step_weights(H, 2, 0.25)) for w in seen)


def test_direct_distillation_needs_timesteps_on_the_teachers_grid(trained_teacher):
    head = copy.deepcopy(trained_teacher)
    batches = iter([(toy_batch(8, torch.Generator().manual_seed(0))[0],
                     toy_batch(8, torch.Generator().manual_seed(0))[1], None)])
    with pytest.raises(ConfigError, match="not on the teacher's DDIM grid"):
        train_student(head, batches, DistillConfig(steps=1, timesteps=(44, 20)), log=None)
    with pytest.raises(ConfigError, match="teacher eta"):
        train_student(copy.deepcopy(trained_teacher), batches, DistillConfig(steps=1, teacher_eta=2.0), log=None)
    with pytest.raises(ConfigError, match="direct method only"):
        train_student(copy.deepcopy(trained_teacher), batches,
                      DistillConfig(steps=1, method="consistency", teacher_eta=1.0), log=None)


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
    with pytest.raises(ValueError, match="student_prediction"):
        DiffusionHead(A, H, C, HeadConfig(down_dims=[16, 32], step_embed_dim=8, n_groups=4, student_prediction="v"))


def test_an_ema_student_is_written_in_place_of_the_last_iterate(trained_teacher):
    """With ``ema`` the student written is the average of its iterates: other weights than the last
    iterate of the same run (same seed, so the same iterates), and a student as good."""
    ref_cond = toy_batch(128, torch.Generator().manual_seed(7))[1]
    ddim16 = samples(copy.deepcopy(trained_teacher), ref_cond, num_inference_steps=16)
    ddim1 = samples(copy.deepcopy(trained_teacher), ref_cond, num_inference_steps=1)
    heads, reports = {}, {}
    for ema in (False, True):
        head = copy.deepcopy(trained_teacher)
        head.set_sampler(num_inference_steps=16)
        reports[ema] = train_student(head, toy_stream(3), DistillConfig(steps=150, lr=3e-3, timesteps=(45,),
                                                                        pairs=512, ema=ema, seed=5), log=None)
        heads[ema] = head
    assert reports[True]["ema"] and not reports[False]["ema"] and reports[True]["seed"] == 5
    assert reports[True]["loss"] == pytest.approx(reports[False]["loss"])  # the same iterates
    last, avg = heads[False].student.state_dict(), heads[True].student.state_dict()
    assert max(float((last[k] - avg[k]).abs().max()) for k in last if last[k].is_floating_point()) > 1e-4
    err = err_to(ddim16)
    for ema, head in heads.items():
        cd1 = samples(head, ref_cond, kind="consistency", consistency_timesteps=[45])
        assert err(cd1) < 0.02 * err(ddim1), (ema, err(cd1), err(ddim1))


def test_k_stochastic_teacher_paths_average_into_a_target_with_k_fold_less_noise(trained_teacher):
    """At eta 1 one teacher path from x is a noisy draw around the mean the student regresses; the
    mean of K paths from the same x has about K-fold less variance (across the injected noise)
    and the same centre.  At eta 0 the path is deterministic and K changes nothing."""
    head = copy.deepcopy(trained_teacher)
    head.set_sampler(num_inference_steps=16)
    cond = toy_batch(4, torch.Generator().manual_seed(9))[1]
    x = torch.randn((4, H, A), generator=torch.Generator().manual_seed(10))
    start = torch.zeros(4, dtype=torch.long)

    def draws(k, eta=1.0, n=48):
        return torch.stack([teacher_endpoint(head, x, start, cond, eta=eta, samples=k,
                                             generator=torch.Generator().manual_seed(100 + i)) for i in range(n)])

    one, eight = draws(1), draws(8)
    var1, var8 = float(one.var(0).mean()), float(eight.var(0).mean())
    assert var1 > 1e-4  # the stochastic teacher's end does move with its noise
    assert 4.0 < var1 / var8 < 16.0, (var1, var8)
    # the same centre: the two means differ by about their standard errors, not by the spread
    assert float((one.mean(0) - eight.mean(0)).pow(2).mean()) < 0.25 * var1
    det = teacher_endpoint(head, x, start, cond, eta=0.0, samples=8)
    torch.testing.assert_close(det, teacher_endpoint(head, x, start, cond, eta=0.0))
    with pytest.raises(ConfigError, match="teacher samples"):
        train_student(copy.deepcopy(trained_teacher), toy_stream(0), DistillConfig(steps=1, teacher_samples=4),
                      log=None)
    report = train_student(copy.deepcopy(trained_teacher), toy_stream(0),
                           DistillConfig(steps=2, teacher_eta=1.0, teacher_samples=2, pairs=128), log=None)
    assert report["teacher_samples"] == 2
