import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ObsDecoder, RSSMRollout

from torchrl_dmwm.modules.actor_critic import make_actor, make_value
from torchrl_dmwm.modules.observation import (
    PixelDecoder,
    _is_subpixel_exact,
    postprocess_pixels,
    preprocess_pixels,
    subpixel_conv_transpose2d,
)
from torchrl_dmwm.modules.world_model import DMWMWorldModel

SIZES = dict(belief_dim=16, state_dim=4, hidden_dim=16, embedding_dim=32)


def vector_batch(batch=3, steps=6, obs_dim=5, action_dim=2):
    return TensorDict(
        {
            "action": torch.rand(batch, steps, action_dim) * 2 - 1,
            "is_init": torch.zeros(batch, steps, 1, dtype=torch.bool),
            ("next", "observation"): torch.randn(batch, steps, obs_dim),
            ("next", "reward"): torch.randn(batch, steps, 1),
        },
        [batch, steps],
    )


def pixel_batch(batch=2, steps=3, action_dim=2):
    return TensorDict(
        {
            "action": torch.rand(batch, steps, action_dim) * 2 - 1,
            ("next", "pixels"): torch.randint(0, 256, (batch, steps, 3, 64, 64), dtype=torch.uint8),
            ("next", "reward"): torch.randn(batch, steps, 1),
        },
        [batch, steps],
    )


def simple_loss(wm, td):
    obs = wm.obs_key
    out = wm(td.copy())
    reco = (out["next", f"reco_{obs}"] - out["next", f"{obs}_target"]).pow(2).mean()
    kl = torch.distributions.kl_divergence(
        torch.distributions.Normal(out["next", "posterior_mean"], out["next", "posterior_std"]),
        torch.distributions.Normal(out["next", "prior_mean"], out["next", "prior_std"]),
    ).mean()
    reward = (out["next", "reward"] - td["next", "reward"]).pow(2).mean()
    loss = reco + kl + reward
    if "continue_logits" in out["next"].keys():
        loss = loss + out["next", "continue_logits"].pow(2).mean()
    return loss


class TestWorldModel:
    def test_vector_keys_and_shapes(self):
        wm = DMWMWorldModel((5,), 2, **SIZES)
        out = wm(vector_batch())
        shapes = {
            ("next", "prior_mean"): 4,
            ("next", "prior_std"): 4,
            ("next", "posterior_mean"): 4,
            ("next", "posterior_std"): 4,
            ("next", "state"): 4,
            ("next", "belief"): 16,
            ("next", "features"): 20,
            ("next", "encoded_latents"): 32,
            ("next", "reco_observation"): 5,
            ("next", "reward"): 1,
        }
        for key, dim in shapes.items():
            assert out[key].shape == (3, 6, dim), key
        torch.testing.assert_close(
            out["next", "features"],
            torch.cat([out["next", "belief"], out["next", "state"]], -1),
        )
        assert (out["next", "prior_std"] >= 0.1).all()
        assert (out["next", "posterior_std"] >= 0.1).all()

    @pytest.mark.pixels
    def test_pixel_keys_shapes_and_paper_sizes(self):
        wm = DMWMWorldModel((3, 64, 64), 2)
        out = wm(pixel_batch())
        assert out["next", "encoded_latents"].shape == (2, 3, 1024)
        assert out["next", "features"].shape == (2, 3, 230)
        assert out["next", "reco_pixels"].shape == (2, 3, 3, 64, 64)
        target = out["next", "pixels_target"]
        assert target.dtype == torch.float32
        assert target.min() >= -0.5 and target.max() < 0.5

    def test_from_env_reads_specs(self):
        from torchrl.envs import GymEnv

        env = GymEnv("Pendulum-v1")
        wm = DMWMWorldModel.from_env(env, **SIZES)
        assert wm.obs_key == "observation"
        assert wm.obs_shape == (3,)
        assert wm.action_dim == 1

    @pytest.mark.parametrize("pixels", [False, True])
    def test_gradients_reach_every_parameter(self, pixels):
        if pixels:
            wm = DMWMWorldModel(
                (3, 64, 64),
                2,
                cnn_channels=4,
                embedding_dim=128,
                belief_dim=16,
                state_dim=4,
                hidden_dim=16,
                continuation=True,
            )
            td = pixel_batch(steps=2)
        else:
            wm = DMWMWorldModel((5,), 2, **SIZES, continuation=True)
            td = vector_batch()
        simple_loss(wm, td).backward()
        for name, param in wm.named_parameters():
            assert param.grad is not None, name
            assert param.grad.abs().sum() > 0, name

    def test_rollout_matches_torchrl_rssm_rollout(self):
        wm = DMWMWorldModel((5,), 2, **SIZES, start="stored")
        td = vector_batch(batch=4, steps=7)
        td["state"] = torch.randn(4, 7, 4)
        td["belief"] = torch.randn(4, 7, 16)
        encoder = wm[0][0]
        encoder(td)
        reference = RSSMRollout(
            TensorDictModule(
                wm.prior,
                in_keys=["state", "belief", "action"],
                out_keys=[("next", "prior_mean"), ("next", "prior_std"), "_", ("next", "belief")],
            ),
            TensorDictModule(
                wm.posterior,
                in_keys=[("next", "belief"), ("next", "encoded_latents")],
                out_keys=[
                    ("next", "posterior_mean"),
                    ("next", "posterior_std"),
                    ("next", "state"),
                ],
            ),
        )
        torch.manual_seed(3)
        expected = reference(td.clone())
        torch.manual_seed(3)
        ours = wm[0][1](td.clone())
        for key in wm[0][1].out_keys:
            torch.testing.assert_close(ours[key], expected[key], rtol=1e-5, atol=1e-6)

    def test_is_init_resets_belief_and_state(self):
        wm = DMWMWorldModel((5,), 2, **SIZES)
        td = vector_batch(batch=2, steps=6)
        td["is_init"][0, 3] = True
        torch.manual_seed(5)
        out = wm(td.clone())
        torch.manual_seed(5)
        free = wm(td.clone().set("is_init", torch.zeros_like(td["is_init"])))
        # before the boundary the two rollouts agree (deterministic parts)
        torch.testing.assert_close(
            out["next", "prior_mean"][:, :3], free["next", "prior_mean"][:, :3]
        )
        # at the boundary the prior starts from zeros, whatever came before
        zeros_state = torch.zeros(1, 4)
        zeros_belief = torch.zeros(1, 16)
        mean, std, _, belief = wm.prior(zeros_state, zeros_belief, td["action"][0:1, 3])
        torch.testing.assert_close(out["next", "prior_mean"][0, 3], mean[0])
        torch.testing.assert_close(out["next", "belief"][0, 3], belief[0])
        assert not torch.allclose(free["next", "belief"][0, 3], belief[0])
        # the other sequence is untouched (same noise draws)
        torch.testing.assert_close(out["next", "belief"][1], free["next", "belief"][1])

    def test_start_from_zeros_by_default(self):
        wm = DMWMWorldModel((5,), 2, **SIZES)
        td = vector_batch(batch=2, steps=3)
        td["state"] = torch.randn(2, 3, 4)
        td["belief"] = torch.randn(2, 3, 16)
        out = wm(td.clone())
        _, _, _, belief = wm.prior(torch.zeros(2, 4), torch.zeros(2, 16), td["action"][:, 0])
        torch.testing.assert_close(out["next", "belief"][:, 0], belief)

    def test_same_seed_same_output(self):
        torch.manual_seed(1)
        wm_a = DMWMWorldModel((5,), 2, **SIZES)
        torch.manual_seed(1)
        wm_b = DMWMWorldModel((5,), 2, **SIZES)
        td = vector_batch()
        torch.manual_seed(2)
        out_a = wm_a(td.clone())
        torch.manual_seed(2)
        out_b = wm_b(td.clone())
        assert (out_a == out_b).all()
        out_c = wm_a(td.clone())
        assert not torch.equal(out_a["next", "state"], out_c["next", "state"])

    @pytest.mark.parametrize("shape", [(2, 3), ()])
    def test_any_leading_batch_shape_equals_the_flat_batch(self, shape):
        wm = DMWMWorldModel((5,), 2, **SIZES)
        n = max(1, int(torch.tensor(shape).prod()))
        flat = vector_batch(batch=n)
        nested = flat.clone().reshape(*shape, 6)
        torch.manual_seed(3)
        out_flat = wm(flat)
        torch.manual_seed(3)
        out_nested = wm(nested)
        assert out_nested.batch_size == (*shape, 6)
        for key in [("next", "state"), ("next", "belief"), ("next", "prior_mean")]:
            assert torch.equal(out_nested[key].reshape(out_flat[key].shape), out_flat[key]), key

    def test_missing_key_and_wrong_shape_raise(self):
        wm = DMWMWorldModel((5,), 2, **SIZES)
        td = vector_batch()
        with pytest.raises(KeyError, match="'observation'"):
            wm(td.exclude(("next", "observation")))
        with pytest.raises(KeyError, match="action"):
            wm(td.exclude("action"))
        bad = td.clone()
        bad["next", "observation"] = torch.randn(3, 6, 7)
        with pytest.raises(ValueError, match=r"observation.*\(7,\).*expected \(5,\)"):
            wm(bad)
        bad = td.clone()
        bad["action"] = torch.randn(3, 6, 3)
        with pytest.raises(ValueError, match=r"'action'.*expected \(2,\)"):
            wm(bad)
        with pytest.raises(ValueError, match="belief_dim"):
            DMWMWorldModel((5,), 2, belief_dim=8, hidden_dim=16)
        with pytest.raises(ValueError, match="64x64"):
            DMWMWorldModel((3, 32, 32), 2)
        with pytest.raises(ValueError, match=r"\(64, 64, 3\), channels last.*ToTensorImage"):
            DMWMWorldModel((64, 64, 3), 2)  # a TorchRL pixel env before ToTensorImage
        # float64 observations (a gym env without DoubleToFloat) or actions are named
        for key in (("next", "observation"), "action"):
            bad = td.clone()
            bad[key] = bad[key].double()
            with pytest.raises(
                TypeError,
                match=rf"{key[-1] if isinstance(key, tuple) else key}.*float64.*DoubleToFloat",
            ):
                wm(bad)

    @pytest.mark.parametrize(
        ("args", "kwargs", "message"),
        [
            (((5,), 0), {}, "action_dim=0"),
            (((5,), 2), dict(state_dim=0), "state_dim=0"),
            (((5,), 2), dict(belief_dim=-4, hidden_dim=-4), "belief_dim=-4, hidden_dim=-4"),
            (((5,), 2), dict(embedding_dim=0), "embedding_dim=0"),
            (((0,), 2), {}, r"obs_shape must be .* got \(0,\)"),
            (((3, 64, 64), 2), dict(bit_depth=0), r"bit_depth must be in \[1, 8\]"),
            (((3, 64, 64), 2), dict(bit_depth=9), r"bit_depth must be in \[1, 8\]"),
            (((5,), 2), dict(min_std=-1.0), "min_std must be >= 0"),
        ],
    )
    def test_sizes_and_bit_depth_out_of_range_are_refused(self, args, kwargs, message):
        with pytest.raises(ValueError, match=message):
            DMWMWorldModel(*args, **kwargs)

    def test_prior_step(self):
        wm = DMWMWorldModel((5,), 2, **SIZES)
        step = wm.prior_step(sample=False)
        td = TensorDict(
            {"state": torch.randn(7, 4), "belief": torch.randn(7, 16), "action": torch.rand(7, 2)},
            [7],
        )
        mean, std, _, belief = wm.prior(td["state"], td["belief"], td["action"])
        out = step(td.clone())
        torch.testing.assert_close(out["state"], mean)
        torch.testing.assert_close(out["belief"], belief)
        # sample=True (the default): z ~ N(mean, std) of the same prior
        many = TensorDict({k: v[:1].expand(4000, *v.shape[1:]) for k, v in td.items()}, [4000])
        nested = wm.prior_step(out_prefix=("next",))(many)
        torch.testing.assert_close(nested["next", "belief"], belief[:1].expand(4000, -1))
        noise = (nested["next", "state"] - mean[:1]) / std[:1]
        assert noise.mean(0).abs().max() < 0.1 and (noise.std(0) - 1).abs().max() < 0.1
        # [B, T] and [] starts: the same transition as the flat batch
        grid = step(td[:6].clone().reshape(2, 3))
        torch.testing.assert_close(grid["state"], mean[:6].reshape(2, 3, -1))
        torch.testing.assert_close(grid["belief"], belief[:6].reshape(2, 3, -1))
        torch.testing.assert_close(step(td[0].clone())["belief"], belief[0])


class TestPixels:
    @pytest.mark.parametrize("bit_depth", range(1, 9))
    def test_preprocessing_quantises_to_the_bit_depth(self, bit_depth):
        pixels = torch.arange(256, dtype=torch.uint8)
        bins = 2**bit_depth
        expected = torch.div(pixels, 256 // bins, rounding_mode="floor").float() / bins - 0.5
        assert torch.equal(preprocess_pixels(pixels, bit_depth, noise=False), expected)
        noise = preprocess_pixels(pixels, bit_depth) - expected
        assert (noise >= 0).all() and (noise <= 1 / bins).all() and noise.std() > 0.2 / bins

    def test_bit_depth_preprocessing(self):
        pixels = torch.arange(256, dtype=torch.uint8).view(1, 1, 16, 16).expand(1, 3, 16, 16)
        clean = preprocess_pixels(pixels, bit_depth=5, noise=False)
        assert clean.min() == -0.5
        assert clean.unique().numel() == 32
        noisy = preprocess_pixels(pixels, bit_depth=5, noise=True)
        assert ((noisy - clean) >= 0).all() and ((noisy - clean) < 1 / 32).all()
        back = postprocess_pixels(noisy, bit_depth=5)
        assert back.dtype == torch.uint8
        assert torch.equal(back, (pixels // 8) * 8)
        with pytest.raises(TypeError, match="uint8"):
            preprocess_pixels(pixels.float())


class TestActorCritic:
    def test_actor_and_value(self):
        spec = Bounded(-1.0, 1.0, (2,))
        actor = make_actor(spec, state_dim=4, belief_dim=16, num_cells=16)
        value = make_value(state_dim=4, belief_dim=16, num_cells=16)
        td = TensorDict({"state": torch.randn(9, 4), "belief": torch.randn(9, 16)}, [9])
        out = value(actor(td))
        assert out["action"].shape == (9, 2)
        assert out["action"].abs().max() <= 1
        assert out["state_value"].shape == (9, 1)
        linears = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)]
        assert len(linears) == 5  # 4 hidden layers of Dreamer-v1 + output
        with pytest.raises(TypeError, match="bounded"):
            from torchrl.data import Unbounded

            make_actor(Unbounded((2,)))
        with pytest.raises(ValueError, match="make_actor: depth=4, num_cells=0"):
            make_actor(spec, num_cells=0)
        with pytest.raises(ValueError, match="make_value: depth=-1, num_cells=16"):
            make_value(depth=-1, num_cells=16)

    def test_truncated_normal_actor(self):
        torch.manual_seed(0)
        spec = Bounded(-1.0, 1.0, (2,))
        actor = make_actor(
            spec, state_dim=4, belief_dim=16, num_cells=16, distribution="trunc_normal"
        )
        td = TensorDict({"state": torch.randn(9, 4), "belief": torch.randn(9, 16)}, [9])
        out = actor(td.clone())
        assert out["action"].shape == (9, 2) and out["action"].abs().max() <= 1
        # DreamerV2's head: loc = tanh(.), scale = 2 sigmoid(. / 2) + 0.1, ~1.1 at the start
        assert out["loc"].abs().max() < 1
        assert ((out["scale"] > 0.1) & (out["scale"] < 2.1)).all()
        assert (out["scale"] - 1.1).abs().max() < 0.2
        # the sample is reparameterised: gradients reach every layer
        loss = actor(td.clone())["action"].square().sum()
        grads = torch.autograd.grad(loss, list(actor.parameters()))
        assert all(torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads)
        # the deterministic action is the truncated Normal's mean
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            deterministic = actor(td.clone())
        dist = actor.get_dist(td.clone())
        torch.testing.assert_close(deterministic["action"], dist.mean)
        with pytest.raises(ValueError, match="distribution"):
            make_actor(spec, distribution="normal")
        with pytest.raises(ValueError, match=r"\[-1, 1\]"):
            make_actor(Bounded(-2.0, 2.0, (2,)), distribution="trunc_normal")


@pytest.mark.parametrize("subpixel", [True, False])
@pytest.mark.parametrize("channels_last", [True, False])
def test_pixel_decoder_rewrites_equal_torchrl_decoder(channels_last, subpixel):
    torch.manual_seed(0)
    decoder = PixelDecoder(
        latent_dim=20, channels=4, channels_last=channels_last, subpixel=subpixel
    )
    state, belief = torch.randn(2, 3, 8), torch.randn(2, 3, 12)
    ours = decoder(state, belief)
    # TorchRL's ObsDecoder as it ships (its own ReLUs, convolutions throughout), same parameters
    torchrl = ObsDecoder(channels=4, latent_dim=20)
    torchrl.load_state_dict(decoder.decoder.state_dict())
    reference = torchrl(state, belief)
    assert ours.shape == reference.shape == (2, 3, 3, 64, 64)
    torch.testing.assert_close(ours, reference, atol=1e-5, rtol=1e-5)
    grads = torch.autograd.grad(ours.square().sum(), list(decoder.parameters()))
    expected = torch.autograd.grad(reference.square().sum(), list(torchrl.parameters()))
    for got, want in zip(grads, expected, strict=True):
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize(("kernel", "stride", "bias"), [(6, 2, True), (4, 2, False), (6, 3, True)])
def test_subpixel_conv_transpose2d_is_the_transposed_convolution(kernel, stride, bias):
    torch.manual_seed(0)
    images = torch.randn(3, 5, 7, 6, requires_grad=True)
    weight = torch.randn(5, 4, kernel, kernel, requires_grad=True)
    b = torch.randn(4, requires_grad=True) if bias else None
    ours = subpixel_conv_transpose2d(images, weight, b, stride)
    reference = F.conv_transpose2d(images, weight, b, stride=stride)
    assert ours.shape == reference.shape == (3, 4, 6 * stride + kernel, 5 * stride + kernel)
    torch.testing.assert_close(ours, reference, atol=1e-5, rtol=1e-5)
    inputs = [t for t in (images, weight, b) if t is not None]
    grads = torch.autograd.grad(ours.square().sum(), inputs)
    expected = torch.autograd.grad(reference.square().sum(), inputs)
    for got, want in zip(grads, expected, strict=True):
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize(
    "layer",
    [
        nn.ConvTranspose2d(2, 2, 6, stride=2, padding=1),
        nn.ConvTranspose2d(2, 2, 6, stride=2, output_padding=1),
        nn.ConvTranspose2d(2, 2, 6, stride=2, dilation=2),
        nn.ConvTranspose2d(2, 2, 6, stride=2, groups=2),
        nn.ConvTranspose2d(2, 2, 6, stride=(2, 1)),
        nn.ConvTranspose2d(2, 2, (6, 4), stride=2),
        nn.ConvTranspose2d(2, 2, 5, stride=2),
    ],
)
def test_the_subpixel_form_refuses_layers_it_cannot_compute_exactly(layer):
    assert not _is_subpixel_exact(layer)
    assert _is_subpixel_exact(nn.ConvTranspose2d(2, 2, 6, stride=2))


def test_pixel_decoder_rewrites_only_the_6x6_layers():
    decoder = PixelDecoder(latent_dim=20, channels=4)
    rewritten = [_is_subpixel_exact(layer) for layer in decoder.decoder.decoder[1:]]
    assert rewritten == [False, False, False, True, False, True]  # ReLUs and 5x5 kept
