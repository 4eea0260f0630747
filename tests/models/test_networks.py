"""Shapes, dtypes and behaviour of the networks in bridge.models."""

import pytest
import torch

from bridge.models import (
    ConditionalUnet1D,
    DiffusionHead,
    DinoV2Encoder,
    LatentAdapter,
    LatentRefiner,
    PerceiverAdapter,
    ResidualMLPAdapter,
    Router,
    SceneTokenizer,
)
from bridge.models.diffusion import HeadConfig
from bridge.models.unet1d import MatmulConv1d, MatmulConvTranspose1d, mish

torch.set_num_threads(1)

TINY_DINO = dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, patch_size=14)


def test_unet_shapes_and_cached_conditioning():
    torch.manual_seed(0)
    net = ConditionalUnet1D(action_dim=10, cond_dim=48, down_dims=(16, 32, 64), kernel_size=5, n_groups=8,
                            step_embed_dim=32).eval()
    x, cond, t = torch.randn(3, 24, 10), torch.randn(3, 48), torch.tensor([0, 10, 49])
    y = net(x, t, cond)
    assert y.shape == (3, 24, 10) and y.dtype == torch.float32
    # the cached FiLM conditioning is the same maths as passing cond every call
    torch.testing.assert_close(net(x, t, cond_film=net.prepare_cond(cond)), y)
    # conditioning matters: a different cond changes the output
    assert (net(x, t, torch.randn(3, 48)) - y).abs().max() > 1e-4
    with pytest.raises(ValueError, match="divisible"):
        net(torch.randn(1, 10, 10), t[:1], cond[:1])


def test_paper_unet_sizes_and_bf16_path_matches_fp32():
    base = ConditionalUnet1D(10, 1536, (128, 256, 512))
    support = ConditionalUnet1D(10, 1536, (96, 192, 384))
    n_base = sum(p.numel() for p in base.parameters())
    n_sup = sum(p.numel() for p in support.parameters())
    assert n_sup < 0.7 * n_base  # the support expert is the smaller head
    net = ConditionalUnet1D(10, 64, (32, 64)).eval()
    x, c = torch.randn(2, 24, 10), torch.randn(2, 64)
    ref = net(x, 3, c)
    low = net.to(torch.bfloat16)(x.bfloat16(), 3, c.bfloat16())
    assert low.dtype == torch.bfloat16
    assert (low.float() - ref).abs().max() < 0.1 * ref.abs().max()


@pytest.mark.parametrize("kind,kernel,stride,bias", [
    ("conv", 5, 1, True), ("conv", 1, 1, True), ("conv", 3, 1, False), ("conv", 3, 2, True), ("up", 4, 2, True)])
def test_packed_matmul_conv_equals_the_native_conv(kind, kernel, stride, bias):
    torch.manual_seed(0)
    if kind == "conv":
        conv = MatmulConv1d(24, 16, kernel, stride=stride, padding=kernel // 2, bias=bias)
    else:
        conv = MatmulConvTranspose1d(24, 16, kernel, stride=stride, padding=1, bias=bias)
    x = torch.randn(3, 24, 12)
    with torch.no_grad():
        ref = conv(x)  # unpacked: the native kernel
        conv.pack()
        torch.testing.assert_close(conv(x), ref, atol=1e-5, rtol=1e-5)
        low = conv.to(torch.bfloat16)
        low.pack()
        assert ((low(x.bfloat16()).float() - ref).abs().max() < 0.05 * ref.abs().max())


def test_diffusion_loss_is_masked_by_action_is_pad():
    torch.manual_seed(0)
    head = DiffusionHead(4, 8, 16, HeadConfig(down_dims=[16, 32], n_groups=8))
    a, c = torch.randn(2, 8, 4), torch.randn(2, 16)
    pad = torch.zeros(2, 8, dtype=torch.bool)
    pad[0, 5:] = True
    loss = head.loss(a, c, pad, torch.Generator().manual_seed(0))
    # the same draw by hand: noise, then timesteps, from the same generator
    gen = torch.Generator().manual_seed(0)
    noise = torch.randn(a.shape, generator=gen)
    t = torch.randint(0, 50, (2,), generator=gen)
    err = (head.unet(head.train_scheduler.add_noise(a, noise, t), t, c) - noise) ** 2
    torch.testing.assert_close(loss, err[~pad].mean())
    assert not torch.isclose(loss, err.mean())
    assert head.loss(a, c, None, torch.Generator().manual_seed(0)).item() == pytest.approx(err.mean().item(), rel=1e-5)


def test_tiny_diffusion_head_overfits_and_samples_back_toy_trajectories():
    """Two distinct trajectories, each tied to a conditioning vector: sampling must reproduce them."""
    torch.manual_seed(0)
    H = 8
    s = torch.linspace(0, 1, H)
    traj = torch.stack([
        torch.stack([0.8 * torch.sin(3 * s), 0.6 * s - 0.3], -1),
        torch.stack([-0.7 * s, 0.5 * torch.cos(4 * s)], -1),
    ])  # (2, H, 2), inside [-1, 1] as normalised actions are
    cond = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    head = DiffusionHead(2, H, 2, HeadConfig(down_dims=[32, 64], n_groups=8, num_inference_steps=16))
    steps = 600
    opt = torch.optim.AdamW(head.parameters(), lr=2e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 1 - i / steps)
    gen = torch.Generator().manual_seed(0)
    for _ in range(steps):
        idx = torch.randint(0, 2, (32,), generator=gen)
        loss = head.loss(traj[idx], cond[idx], generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    head.eval()
    out = head.sample(cond.repeat(4, 1), torch.Generator().manual_seed(1))  # (8, H, 2)
    err = (out - traj.repeat(4, 1, 1)).abs()
    # the two trajectories are ~0.8 apart on average: a mode-averaging or untrained head fails this
    assert err.mean() < 0.04, f"mean abs error {err.mean():.3f}"
    assert err.max() < 0.25, f"max abs error {err.max():.3f}"
    # seeded sampling is reproducible
    again = head.sample(cond.repeat(4, 1), torch.Generator().manual_seed(1))
    torch.testing.assert_close(out, again)
    # stochastic DDIM (eta = 1) lands on the same trajectories, reproducibly, along a different path
    head.ddim_eta = 1.0
    noisy = head.sample(cond.repeat(4, 1), torch.Generator().manual_seed(1))
    assert (noisy - traj.repeat(4, 1, 1)).abs().mean() < 0.04
    assert not torch.allclose(noisy, out)
    torch.testing.assert_close(noisy, head.sample(cond.repeat(4, 1), torch.Generator().manual_seed(1)))


def test_dinov2_random_init_patch_tokens_and_cls():
    enc = DinoV2Encoder(None, image_size=56, config_overrides=TINY_DINO)
    img = torch.rand(2, 1, 3, 40, 48)  # resized to 56 x 56 inside -> 4 x 4 patches
    tok = enc(img)
    assert tok.shape == (2, 16, 32) and tok.dtype == torch.float32 and enc.n_tokens() == 16
    assert enc(torch.rand(2, 2, 3, 56, 56)).shape == (2, 32, 32)  # two frames -> tokens concatenated
    cls = DinoV2Encoder(None, image_size=56, cls_only=True, config_overrides=TINY_DINO)
    assert cls(torch.rand(2, 3, 56, 56)).shape == (2, 1, 32)
    # frozen backbone: no trainable parameters, stays in eval mode
    assert not any(p.requires_grad for p in enc.parameters())
    enc.train()
    assert not enc.backbone.training
    ft = DinoV2Encoder(None, image_size=56, freeze=False, config_overrides=TINY_DINO)
    assert all(p.requires_grad for p in ft.parameters())


def test_dinov2_loads_weights_from_a_local_folder(tmp_path):
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    ref = Dinov2Model(Dinov2Config(image_size=56, **TINY_DINO)).eval()
    ref.save_pretrained(tmp_path / "dino")  # the layout of a downloaded facebook/dinov2-* folder
    enc = DinoV2Encoder(str(tmp_path / "dino"), image_size=56).eval()
    img = torch.rand(1, 3, 56, 56)
    with torch.no_grad():
        want = ref(pixel_values=(img - enc.mean) / enc.std).last_hidden_state[:, 1:]
        torch.testing.assert_close(enc(img), want)


def test_dinov2_bad_weights_is_one_line_config_error(tmp_path):
    from bridge.errors import ConfigError

    with pytest.raises(ConfigError, match="cannot load DINOv2 weights from local folder"):
        DinoV2Encoder(str(tmp_path))


def test_token_modules_shapes():
    scene = SceneTokenizer(scene_dim=12, n_frames=3, dim=64, tokens_per_frame=2)
    z = scene(torch.randn(5, 3, 12))
    assert z.shape == (5, 6, 64)
    with pytest.raises(ValueError, match="scene has shape"):
        scene(torch.randn(5, 2, 12))
    perc = PerceiverAdapter(in_dim=32, dim=64, n_queries=8, n_blocks=2, n_heads=4)
    zv = perc(torch.randn(5, 100, 32))
    assert zv.shape == (5, 8, 64)
    adapter = LatentAdapter(state_dim=16, n_obs_steps=3, dim=64, n_tokens=4, n_blocks=2, n_heads=4)
    zl = adapter(torch.randn(5, 3, 16), zv)
    assert zl.shape == (5, 4, 64) and adapter.out_dim == 256
    assert adapter(torch.randn(5, 3, 16), None).shape == (5, 4, 64)  # state tokens only
    # Z_latent depends on the vision tokens (cross-attention is wired)
    s = torch.randn(5, 3, 16)
    assert (adapter(s, zv) - adapter(s, torch.randn_like(zv))).abs().max() > 1e-3
    ref = LatentRefiner(dim=64, n_tokens=4, n_blocks=1, n_heads=4)
    assert ref(zl).shape == (5, 4, 64)


def test_router_adapter_starts_as_identity_residual():
    adapter = ResidualMLPAdapter(in_dim=40, dim=16, hidden=24)
    x = torch.randn(7, 40)
    torch.testing.assert_close(adapter(x), adapter.proj(x))
    router = Router(in_dim=40, horizon=24, dim=16, hidden=24)
    assert router(x).shape == (7, 24)
    chunk = Router(in_dim=40, horizon=24, dim=16, hidden=24, per_step=False)
    p = chunk.probs(x)
    # one probability per chunk, broadcast over the horizon (a vectorised sigmoid may round the
    # columns differently in the last bit, so equal within float tolerance)
    assert p.shape == (7, 24)
    torch.testing.assert_close(p, p[:, :1].expand(-1, 24), atol=1e-6, rtol=0)
    assert torch.all((p > 0) & (p < 1))


def test_router_learns_a_nonlinear_separable_problem():
    """Inside vs outside a sphere: not linearly separable, so the residual MLP must do the work."""
    torch.manual_seed(0)
    x = torch.randn(2000, 8)
    y = (x.norm(dim=1) > 8 ** 0.5).float()
    router = Router(in_dim=8, horizon=4, dim=32, hidden=64)
    opt = torch.optim.Adam(router.parameters(), lr=3e-3)
    for _ in range(400):
        idx = torch.randint(0, 1600, (128,))
        loss = torch.nn.functional.binary_cross_entropy_with_logits(router(x[idx]), y[idx, None].expand(-1, 4))
        opt.zero_grad()
        loss.backward()
        opt.step()
    acc = ((router.probs(x[1600:]) > 0.5).float() == y[1600:, None]).float().mean()
    assert acc > 0.9, f"held-out accuracy {acc:.3f}"


def test_bf16_inference_copy_follows_the_training_weights():
    torch.manual_seed(0)
    head = DiffusionHead(4, 8, 16, HeadConfig(down_dims=[16, 32], n_groups=8, num_inference_steps=4)).eval()
    cond = torch.randn(2, 16)
    ref = head.sample(cond, torch.Generator().manual_seed(0))
    head.set_inference(torch.bfloat16)
    low = head.sample(cond, torch.Generator().manual_seed(0))
    assert (low - ref).abs().max() < 0.1
    head.train()  # an optimiser step changes the weights in place in train mode
    with torch.no_grad():
        for p in head.unet.parameters():
            p.mul_(1.5)
    head.eval()
    low_after = head.sample(cond, torch.Generator().manual_seed(0))  # no set_inference call in between
    head.set_inference(torch.float32)
    new_ref = head.sample(cond, torch.Generator().manual_seed(0))
    assert (new_ref - ref).abs().max() > 0.1
    assert (low_after - new_ref).abs().max() < 0.1
    # a load_state_dict (EMA weights, a checkpoint) in eval mode is picked up as well
    state = {k: v * 0.5 for k, v in head.state_dict().items()}
    head.load_state_dict(state)
    loaded = head.sample(cond, torch.Generator().manual_seed(0))
    assert (loaded - new_ref).abs().max() > 0.1
    # weights edited in place in eval mode: refresh_inference() says so
    with torch.no_grad():
        for p in head.unet.parameters():
            p.mul_(2.0)
    stale = head.sample(cond, torch.Generator().manual_seed(0))
    torch.testing.assert_close(stale, loaded)
    head.refresh_inference()
    assert (head.sample(cond, torch.Generator().manual_seed(0)) - loaded).abs().max() > 0.1


def test_set_sampler_samples_as_a_head_built_with_those_settings():
    torch.manual_seed(0)
    cfg16 = HeadConfig(down_dims=[16, 32], n_groups=8, num_inference_steps=16, ddim_eta=1.0)
    head = DiffusionHead(4, 8, 16, cfg16).eval()
    cond = torch.randn(3, 16)
    before = head.sample(cond, generator=torch.Generator().manual_seed(1))  # caches step FiLMs for 16 steps
    fresh = DiffusionHead(4, 8, 16, HeadConfig(down_dims=[16, 32], n_groups=8, num_inference_steps=4,
                                              ddim_eta=0.0)).eval()
    fresh.load_state_dict(head.state_dict())
    head.set_sampler(num_inference_steps=4, eta=0.0)
    assert head.num_inference_steps == 4 and len(head.sample_scheduler.timesteps) == 4
    a = head.sample(cond, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, fresh.sample(cond, generator=torch.Generator().manual_seed(1)), rtol=1e-4, atol=1e-5)
    assert (a - before).abs().max() > 1e-3  # the 16-step stochastic sample of the same noise differs
    with pytest.raises(ValueError, match="num_inference_steps"):
        head.set_sampler(num_inference_steps=0)


def test_cpu_training_mish_equals_aten_mish_and_its_gradient():
    """unet1d.mish's one-exp training pass: aten's values and gradients, from far below zero to past
    the exp clamp; inference (no gradient) takes aten's kernel itself."""
    import torch.nn.functional as F

    x = torch.cat([torch.linspace(-40, 40, 4001), torch.tensor([-88.0, 19.99, 20.0, 20.01, 60.0, 1e4])])
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    g = torch.randn(x.shape, generator=torch.Generator().manual_seed(0))
    ya, yb = mish(a), F.mish(b)
    assert ya.grad_fn is not None and type(ya.grad_fn).__name__ != type(yb.grad_fn).__name__  # the CPU pass ran
    torch.testing.assert_close(ya, yb, rtol=1e-5, atol=1e-6)
    ya.backward(g)
    yb.backward(g)
    torch.testing.assert_close(a.grad, b.grad, rtol=1e-4, atol=1e-5)
    assert torch.isfinite(a.grad).all()
    with torch.no_grad():
        assert torch.equal(mish(x), F.mish(x))
