import math
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.modules import Actor
from torchrl.objectives import DreamerModelLoss

from torchrl_dmwm.modules.actor_critic import make_actor
from torchrl_dmwm.modules.logic import LINN
from torchrl_dmwm.modules.world_model import DMWMWorldModel
from torchrl_dmwm.objectives.dmwm import DMWMLoss
from torchrl_dmwm.objectives.optim import DMWMOptimizers

SIZES = dict(belief_dim=16, state_dim=4, hidden_dim=16, embedding_dim=16)
ALL_WEIGHTS = (
    "dyn_weight",
    "rep_weight",
    "reco_weight",
    "reward_weight",
    "logic_weight",
    "feedback_posterior_weight",
    "feedback_imagination_weight",
)


def make_loss(pixels=False, actor=True, **kwargs):
    if pixels:
        wm = DMWMWorldModel(
            (3, 64, 64),
            2,
            cnn_channels=4,
            embedding_dim=128,
            belief_dim=16,
            state_dim=4,
            hidden_dim=16,
        )
    else:
        wm = DMWMWorldModel((5,), 2, **SIZES)
    linn = LINN(wm.feature_dim, 2, logic_dim=8, embed_hidden=16, op_hidden=8, depth=3)
    policy = make_actor(Bounded(-1.0, 1.0, (2,)), state_dim=4, belief_dim=16, num_cells=16)
    kwargs.setdefault("imagination_horizon", 4)
    loss = DMWMLoss(wm, linn, actor=policy if actor else None, **kwargs)
    return loss, wm, linn, policy


def make_batch(pixels=False, batch=3, steps=6):
    td = TensorDict(
        {
            "action": torch.rand(batch, steps, 2) * 2 - 1,
            "is_init": torch.zeros(batch, steps, 1, dtype=torch.bool),
            ("next", "reward"): torch.randn(batch, steps, 1),
            ("next", "terminated"): torch.zeros(batch, steps, 1, dtype=torch.bool),
        },
        [batch, steps],
    )
    if pixels:
        td["next", "pixels"] = torch.randint(0, 256, (batch, steps, 3, 64, 64), dtype=torch.uint8)
    else:
        td["next", "observation"] = torch.randn(batch, steps, 5)
    return td


def grads_of(module):
    return {n: p.grad for n, p in module.named_parameters()}


def touched(module):
    return {n for n, g in grads_of(module).items() if g is not None and g.abs().sum() > 0}


class TestKeys:
    def test_default_keys(self):
        loss, *_ = make_loss()
        assert loss.tensor_keys.action == "action"
        assert loss.tensor_keys.reward == "reward"
        assert loss.tensor_keys.observation == "observation"  # taken from the world model
        assert loss.tensor_keys.reco_observation == "reco_observation"
        assert loss.tensor_keys.features == "features"
        assert loss.tensor_keys.prior_mean == "prior_mean"
        pix, *_ = make_loss(pixels=True)
        assert pix.tensor_keys.observation == "pixels"
        assert pix.tensor_keys.observation_target == "pixels_target"

    def test_set_keys_remaps_and_rejects_unknown(self):
        loss, *_ = make_loss()
        loss.set_keys(reward=("extra", "true_reward"))
        assert loss.tensor_keys.reward == ("extra", "true_reward")
        batch = make_batch()
        batch["next", "extra", "true_reward"] = batch["next", "reward"]
        with pytest.raises(KeyError, match="true_reward"):
            loss(batch.exclude(("next", "extra")))
        torch.manual_seed(0)
        same = loss(batch)["loss_model_reward"]
        # the remapped entry is the one read: shifting it (not "reward") moves the loss
        batch["next", "extra", "true_reward"] = batch["next", "reward"] + 100.0
        torch.manual_seed(0)
        shifted = loss(batch)["loss_model_reward"]
        assert torch.isfinite(same) and shifted > same + 1000
        with pytest.raises(ValueError, match="not an accepted tensordict key"):
            loss.set_keys(not_a_key="x")

    @pytest.mark.parametrize("name", ["action", "state", "belief", "is_init", "observation"])
    def test_set_keys_refuses_names_the_world_model_fixes(self, name):
        loss, *_ = make_loss()
        match = f"'{name}': 'other'.*only reward, terminated, traj_ids can"
        with pytest.raises(ValueError, match=match):
            loss.set_keys(**{name: "other"})
        loss.set_keys(**{name: None})  # back to the world model's own name
        assert getattr(loss.tensor_keys, name) == ("observation" if name == "observation" else name)


class TestLossTerms:
    def test_returns_one_tensordict_of_scalars_without_warnings(self):
        loss, *_ = make_loss()
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            out = loss(make_batch())
        assert isinstance(out, TensorDict)
        expected = (
            {
                "loss_model_reco",
                "loss_model_reward",
                "loss_model_dyn",
                "loss_model_rep",
                "loss_logic",
                "loss_logic_reg",
                "loss_feedback_posterior",
                "loss_feedback_imagination",
                "kl",
                "reco_error",
                "consistency_posterior",
                "consistency_imagination",
                "global_chain",
            }
            | {f"logic_r{i}" for i in range(1, 15)}
            | {f"logic_depth_{k}" for k in range(4)}
        )
        assert expected <= set(out.keys())
        for key, value in out.items():
            assert value.shape == (), key
            assert torch.isfinite(value), key
            if not key.startswith("loss_"):
                assert not value.requires_grad, key

    @pytest.mark.parametrize(
        "term, reaches, excludes",
        [
            ("loss_model_reco", {"encoder", "prior", "posterior", "decoder"}, {"reward_net"}),
            ("loss_model_reward", {"encoder", "prior", "posterior", "reward_net"}, {"decoder"}),
            ("loss_model_dyn", {"encoder", "prior", "posterior"}, {"decoder", "reward_net"}),
            ("loss_model_rep", {"encoder", "prior", "posterior"}, {"decoder", "reward_net"}),
            ("loss_feedback_posterior", {"encoder", "prior", "posterior"}, {"decoder"}),
            ("loss_feedback_imagination", {"prior"}, {"encoder", "posterior", "decoder"}),
        ],
    )
    def test_world_model_terms_reach_exactly_their_parameters(self, term, reaches, excludes):
        loss, wm, linn, actor = make_loss(free_nats=0.0)
        loss(make_batch())[term].backward()

        def has_grad(part):
            return any(p.grad is not None and p.grad.abs().sum() > 0 for p in part.parameters())

        for part in reaches:
            assert has_grad(getattr(wm, part)), (term, part)
        for part in excludes:
            assert all(p.grad is None for p in getattr(wm, part).parameters()), (term, part)
        if term == "loss_feedback_imagination":
            prior_ids = {id(p) for p in wm.prior.parameters()}
            for param in wm.parameters():
                if id(param) not in prior_ids:
                    assert param.grad is None
        # frozen modules leave no gradient at all, not even zeros
        assert all(p.grad is None for p in linn.parameters()), term
        assert all(p.grad is None for p in actor.parameters()), term
        assert all(p.requires_grad for p in linn.parameters())  # unfrozen afterwards
        assert all(p.requires_grad for p in actor.parameters())

    def test_a_partial_freeze_of_linn_and_the_actor_is_kept(self):
        loss, wm, linn, actor = make_loss(free_nats=0.0)
        # the first parameter of each frozen (TorchRL's hold_out_net reads only that one)
        frozen = [next(linn.parameters()), next(actor.parameters())]
        for param in frozen:
            param.requires_grad_(False)
        out = loss(make_batch())
        (out["loss_feedback_posterior"] + out["loss_feedback_imagination"]).backward()
        # the feedback terms are still held out of the modules' trainable parameters ...
        assert all(p.grad is None for p in linn.parameters())
        assert all(p.grad is None for p in actor.parameters())
        # ... and afterwards the frozen ones stay frozen, the others trainable
        for module in (linn, actor):
            flags = [p.requires_grad for p in module.parameters()]
            assert flags[0] is False and all(flags[1:])

    @pytest.mark.parametrize("term", ["loss_logic", "loss_logic_reg"])
    def test_logic_terms_reach_only_linn(self, term):
        loss, wm, linn, actor = make_loss()
        loss(make_batch())[term].backward()
        assert all(g is None for g in grads_of(wm).values())
        assert touched(linn)
        assert not touched(actor)

    def test_linn_learns_each_posterior_transition_with_the_action_that_made_it(self, monkeypatch):
        # features_t -> features_{t+1} is made by action[t + 1]: LINN gets action[:, 1:]
        loss, _, linn, _ = make_loss()
        batch = make_batch()
        seen, linn_loss = [], linn.loss
        monkeypatch.setattr(linn, "loss", lambda f, a: seen.append((f, a)) or linn_loss(f, a))
        loss(batch)
        ((features, actions),) = seen
        torch.testing.assert_close(actions, batch["action"][:, 1:])
        posterior = torch.cat([batch["next", "belief"], batch["next", "state"]], -1)
        torch.testing.assert_close(features, posterior)

    def test_posterior_starts_written_back_detached(self):
        loss, wm, *_ = make_loss()
        batch = make_batch()
        loss(batch)
        assert batch["next", "state"].shape == (3, 6, 4)
        assert batch["next", "belief"].shape == (3, 6, 16)
        assert not batch["next", "state"].requires_grad
        assert not batch["next", "belief"].requires_grad

    @pytest.mark.parametrize("weight", ALL_WEIGHTS)
    def test_each_weight_scales_its_own_terms_only(self, weight):
        terms = {
            "logic_weight": {"loss_logic", "loss_logic_reg"},
            "feedback_posterior_weight": {"loss_feedback_posterior"},
            "feedback_imagination_weight": {"loss_feedback_imagination"},
        }.get(weight, {f"loss_model_{weight.removesuffix('_weight')}"})
        batch = make_batch()
        outs = []
        for scale in (1.0, 2.0):
            torch.manual_seed(0)
            loss, *_ = make_loss(free_nats=0.0, **{weight: 0.7 * scale})
            torch.manual_seed(1)
            outs.append(loss(batch))
        losses = {k for k in outs[0].keys() if k.startswith("loss_")}
        assert terms <= losses
        for key in losses:
            expected = 2 * outs[0][key] if key in terms else outs[0][key]
            torch.testing.assert_close(outs[1][key], expected, msg=key)
            assert outs[0][key] != 0, key

    def test_zero_weights_zero_terms(self):
        loss, *_ = make_loss(**{w: 0.0 for w in ALL_WEIGHTS})
        out = loss(make_batch())
        for key in out.keys():
            if key.startswith("loss_"):
                assert out[key] == 0, key
        assert "loss_logic" not in out.keys()  # LINN not evaluated at all
        assert "loss_feedback_imagination" not in out.keys()

    def test_baseline_still_trains_and_measures_linn(self):
        loss, wm, linn, _ = make_loss(
            feedback_posterior_weight=0.0, feedback_imagination_weight=0.0
        )
        out = loss(make_batch())
        # System 2 trains on the posterior features; nothing of it flows back into System 1
        (out["loss_logic"] + out["loss_logic_reg"] + out["loss_feedback_posterior"]).backward()
        assert touched(linn) and not touched(wm)
        assert out["loss_feedback_posterior"] == 0
        assert 0 < out["consistency_posterior"] < 1
        assert "loss_feedback_imagination" not in out.keys()

    @pytest.mark.parametrize("depth", [None, 0, 1])
    def test_posterior_feedback_reads_phi_at_its_depth(self, depth):
        loss, _, linn, _ = make_loss(feedback_posterior_weight=0.5, feedback_posterior_depth=depth)
        batch = make_batch()
        with linn.deterministic_order():  # AND / OR swap their inputs at random in training
            out = loss(batch)
            # the posterior features the loss used are written back into the batch
            features = torch.cat([batch["next", "belief"], batch["next", "state"]], -1)
            with torch.no_grad():
                actions = batch["action"][..., 1:, :]
                consistency = linn.consistency(features, actions, depth=depth)
        expected = -0.5 * consistency.clamp_min(1e-6).log().mean()
        torch.testing.assert_close(out["loss_feedback_posterior"].detach(), expected)
        torch.testing.assert_close(out["consistency_posterior"], consistency.mean())

    def test_negative_posterior_feedback_depth_raises(self):
        with pytest.raises(ValueError, match="feedback_posterior_depth must be >= 0"):
            make_loss(feedback_posterior_depth=-1)

    @pytest.mark.parametrize("starts", [None, 5])
    def test_imagination_feedback_rolls_the_prior_from_posterior_starts(self, starts, monkeypatch):
        loss, wm, linn, _ = make_loss(imagination_horizon=4, imagination_starts=starts)
        seen = {}
        logic_loss = linn.logic_loss

        def spy(features, actions, **kwargs):
            seen.update(features=features.detach(), actions=actions, **kwargs)
            return logic_loss(features, actions, **kwargs)

        monkeypatch.setattr(linn, "logic_loss", spy)
        prior_calls, prior_forward = [], wm.prior.forward

        def prior_spy(*args):
            outputs = prior_forward(*args)
            prior_calls.append([t.detach() for t in (*args, *outputs)])
            return outputs

        monkeypatch.setattr(wm.prior, "forward", prior_spy)
        acted = []
        hook = loss.actor.register_forward_hook(lambda m, i, out: acted.append(out.clone()))
        batch = make_batch()  # 3 x 6 posterior states
        out = loss(batch)
        hook.remove()
        n = 18 if starts is None else starts
        features, actions = seen["features"], seen["actions"]
        assert features.shape == (n, 4 + 1, wm.feature_dim) and actions.shape == (n, 4, 2)
        assert seen["negatives"] == 0  # Eq. 12 alone
        # the rollouts start from distinct posterior states of the batch
        posterior = torch.cat([batch["next", "belief"], batch["next", "state"]], -1).flatten(0, 1)
        matches = (features[:, 0, None] == posterior[None]).all(-1)
        assert (matches.sum(1) == 1).all() and matches.any(0).sum() == n
        # each step is the prior's sample under the actor's action on the step's latent
        belief, state = features.split([16, 4], -1)
        assert len(acted) == 4
        for t, (call, td) in enumerate(zip(prior_calls[-4:], acted, strict=True)):
            prev_state, prev_belief, action, _, _, next_state, next_belief = call
            torch.testing.assert_close(prev_state, state[:, t])
            torch.testing.assert_close(prev_belief, belief[:, t])
            torch.testing.assert_close(td["state"], state[:, t])
            torch.testing.assert_close(td["action"], actions[:, t])
            torch.testing.assert_close(action, actions[:, t])
            torch.testing.assert_close(next_state, state[:, t + 1])
            torch.testing.assert_close(next_belief, belief[:, t + 1])
        assert actions.abs().max() <= 1 and actions.std() > 0
        assert out["loss_feedback_imagination"].requires_grad

    def test_continuation_head_learns_not_terminated(self):
        wm = DMWMWorldModel((5,), 2, continuation=True, **SIZES)
        linn = LINN(wm.feature_dim, 2, logic_dim=8, embed_hidden=16, op_hidden=8, depth=3)
        loss = DMWMLoss(wm, linn, continue_weight=0.5)
        batch = make_batch()
        batch["next", "terminated"][0, -1] = True
        out = loss(batch)
        with torch.no_grad():  # the head on the posterior the loss wrote back
            logits = wm.continue_net(batch["next", "state"], batch["next", "belief"])
        target = torch.ones_like(logits)
        target[0, -1] = 0
        expected = 0.5 * torch.nn.functional.binary_cross_entropy_with_logits(logits, target)
        torch.testing.assert_close(out["loss_model_continue"], expected)
        out["loss_model_continue"].backward()
        assert touched(wm.continue_net) and not touched(linn) and not touched(wm.decoder)
        del batch["next", "terminated"]
        with pytest.raises(KeyError, match="continuation head but the batch has no"):
            loss(batch)

    def test_free_nats_clamp(self):
        loss, wm, *_ = make_loss(free_nats=1e4)
        out = loss(make_batch())
        assert out["loss_model_dyn"] == 1e4
        assert out["loss_model_rep"] == 1e4
        assert out["kl"] < 1e4
        (out["loss_model_dyn"] + out["loss_model_rep"]).backward()
        assert not touched(wm)

    def test_no_actor_skips_imagination_with_message(self, caplog):
        with caplog.at_level("WARNING", logger="torchrl_dmwm"):
            loss, *_ = make_loss(actor=False)
        assert "no actor given" in caplog.text
        out = loss(make_batch())
        assert "loss_feedback_imagination" not in out.keys()


def test_kl_terms_train_one_side_each_and_free_nats_clamp_each_step():
    # Eq. 3's KL split as in DreamerV3: dyn = KL(sg(q) || p) trains the prior only, rep =
    # KL(q || sg(p)) the posterior only; free nats clamp each step's KL (summed over the state)
    loss, *_ = make_loss(actor=False, dyn_weight=0.5, rep_weight=0.1)
    torch.manual_seed(0)
    shape = (2, 3, 4)
    prior_mean, prior_std = torch.randn(shape), torch.rand(shape) + 0.5
    post_mean, post_std = prior_mean + torch.randn(shape), torch.rand(shape) + 0.5
    leaves = [t.requires_grad_() for t in (prior_mean, prior_std, post_mean, post_std)]
    kl = (
        (prior_std / post_std).log()
        + (post_std**2 + (post_mean - prior_mean) ** 2) / (2 * prior_std**2)
        - 0.5
    ).sum(-1)  # [2, 3], closed form
    sorted_kl = kl.detach().flatten().sort().values
    loss.free_nats = sorted_kl[2:4].mean().item()  # three steps below it, three above
    clamped = kl.detach() < loss.free_nats
    assert clamped.any() and not clamped.all()
    zeros = torch.zeros(2, 3, 5)
    data = TensorDict(
        {
            ("next", "prior_mean"): prior_mean,
            ("next", "prior_std"): prior_std,
            ("next", "posterior_mean"): post_mean,
            ("next", "posterior_std"): post_std,
            ("next", "reco_observation"): zeros,
            ("next", "observation_target"): zeros,
            ("next", "reward"): torch.zeros(2, 3, 1),
        },
        [2, 3],
    )
    out = loss._model_losses(data, torch.zeros(2, 3, 1))
    expected = kl.detach().clamp_min(loss.free_nats).mean()
    torch.testing.assert_close(out["loss_model_dyn"], 0.5 * expected)
    torch.testing.assert_close(out["loss_model_rep"], 0.1 * expected)
    torch.testing.assert_close(out["kl"], kl.detach().mean())  # logged unclamped
    for term, trained in (("loss_model_dyn", (0, 1)), ("loss_model_rep", (2, 3))):
        grads = torch.autograd.grad(out[term], leaves, allow_unused=True, retain_graph=True)
        for i, grad in enumerate(grads):
            if i not in trained:
                assert grad is None or not grad.any(), (term, i)
                continue
            per_step = grad.abs().sum(-1)
            assert not per_step[clamped].any(), term  # a clamped step passes no gradient
            assert (per_step[~clamped] > 0).all(), term


class TestDreamerBaselineEquivalence:
    def _torchrl_loss(self, wm, free_nats, pixels):
        reference = DreamerModelLoss(wm, free_nats=free_nats)
        key = "pixels" if pixels else "observation"
        reference.set_keys(pixels=f"{key}_target", reco_pixels=f"reco_{key}")
        return reference

    @pytest.mark.pixels
    @pytest.mark.parametrize("free_nats", [0.0, 3.0])
    def test_pixels_match_dreamer_model_loss(self, free_nats):
        loss, wm, *_ = make_loss(pixels=True, actor=False, free_nats=free_nats)
        batch = make_batch(pixels=True, steps=4)
        reference = self._torchrl_loss(wm, free_nats, pixels=True)
        torch.manual_seed(7)
        ours = loss(batch)
        torch.manual_seed(7)
        theirs, _ = reference(batch)
        torch.testing.assert_close(ours["loss_model_reco"], theirs["loss_model_reco"][0])
        torch.testing.assert_close(ours["loss_model_reward"], theirs["loss_model_reward"][0])
        torch.testing.assert_close(ours["loss_model_dyn"], theirs["loss_model_kl"][0])
        torch.testing.assert_close(ours["loss_model_rep"], theirs["loss_model_kl"][0])
        # gradients: dyn + rep together give the plain KL's gradient
        (ours["loss_model_dyn"] + ours["loss_model_rep"]).backward()
        ours_grad = {n: p.grad.clone() for n, p in wm.named_parameters() if p.grad is not None}
        wm.zero_grad(set_to_none=True)
        theirs["loss_model_kl"].sum().backward()
        theirs_grad = {n: p.grad.clone() for n, p in wm.named_parameters() if p.grad is not None}
        assert ours_grad.keys() == theirs_grad.keys()
        for name in ours_grad:
            torch.testing.assert_close(ours_grad[name], theirs_grad[name], msg=name)

    def test_pixel_reco_error_is_the_per_element_squared_error(self):
        loss, wm, *_ = make_loss(pixels=True, actor=False)
        batch = make_batch(pixels=True)
        torch.manual_seed(3)
        ours = loss(batch)
        torch.manual_seed(3)
        data = wm(batch.copy())
        error = (data["next", "reco_pixels"] - data["next", "pixels_target"]).pow(2)
        torch.testing.assert_close(ours["reco_error"], error.mean())
        torch.testing.assert_close(ours["loss_model_reco"], error.sum((-3, -2, -1)).mean())

    def test_vector_reconstruction_sums_over_observation_dims_only(self):
        loss, wm, *_ = make_loss(actor=False)
        batch = make_batch()
        torch.manual_seed(3)
        ours = loss(batch)
        torch.manual_seed(3)
        data = wm(batch.copy())
        error = (data["next", "reco_observation"] - data["next", "observation_target"]).pow(2)
        torch.testing.assert_close(ours["loss_model_reco"], error.sum(-1).mean())
        torch.testing.assert_close(ours["reco_error"], error.mean())  # per element
        # TorchRL's DreamerModelLoss sums over the last three dims: batch and time too (B * T)
        torch.manual_seed(3)
        theirs, _ = self._torchrl_loss(wm, 3.0, pixels=False)(batch)
        torch.testing.assert_close(theirs["loss_model_reco"][0], error.sum())
        torch.testing.assert_close(ours["loss_model_dyn"], theirs["loss_model_kl"][0])


class TestBadInput:
    def test_missing_keys_and_shapes(self):
        loss, *_ = make_loss()
        batch = make_batch()
        with pytest.raises(KeyError, match="observation"):
            loss(batch.exclude(("next", "observation")))
        with pytest.raises(KeyError, match="reward"):
            loss(batch.exclude(("next", "reward")))
        with pytest.raises(ValueError, match=r"\[B, T\]"):
            loss(batch[0])
        bad = batch.clone()
        bad["next", "reward"] = torch.randn(3, 6, 2)
        with pytest.raises(ValueError, match="reward"):
            loss(bad)
        bad = batch.clone()
        bad["next", "observation"] = torch.randn(3, 6, 4)
        with pytest.raises(ValueError, match="observation"):
            loss(bad)
        bad = batch.clone()
        bad["is_init"][0, 2] = True
        with pytest.raises(ValueError, match="episode boundary"):
            loss(bad)
        bad = batch.clone()
        bad["is_init"] = bad["is_init"].squeeze(-1)  # [B, T]: read along the batch otherwise
        with pytest.raises(ValueError, match=r"'is_init' has shape \(3, 6\), expected \(3, 6, 1\)"):
            loss(bad)
        bad = batch.clone()
        bad["next", "reward"] = bad["next", "reward"].double()  # DMControl's, untransformed
        with pytest.raises(TypeError, match="is torch.float64.*DoubleToFloat"):
            loss(bad)
        # slices of one trajectory each pass; a [T, B] reshape of the sampled slices does not
        slices = batch[:2].clone()  # 2 slices of 6 steps, flat as the buffer samples them
        slices["collector", "traj_ids"] = torch.arange(2)[:, None].expand(2, 6)
        assert torch.isfinite(loss(slices)["loss_model_reco"])
        mixed = slices.reshape(-1).reshape(3, 4)  # its second row: steps of both slices
        with pytest.raises(ValueError, match=r"a slice mixes trajectories.*reshape\(B, T\)"):
            loss(mixed)
        loss.set_keys(traj_ids="episode")  # the key is the caller's: renamed, the other is not read
        assert torch.isfinite(
            loss(mixed.rename_key_(("collector", "traj_ids"), "other"))["loss_model_reco"]
        )
        mixed["episode"] = mixed["other"]
        with pytest.raises(ValueError, match="'episode' changes along its time dim"):
            loss(mixed)
        with pytest.raises(ValueError, match="imagination_starts must be >= 1 or None, got 0"):
            DMWMLoss(loss.world_model, loss.linn, imagination_starts=0)

    def test_a_decoder_of_the_wrong_shape_raises(self):
        loss, wm, *_ = make_loss()
        wm.decoder.forward = lambda state, belief: torch.zeros(*state.shape[:-1], 4)
        with pytest.raises(ValueError, match=r"reco_observation.*\(3, 6, 4\).*\(3, 6, 5\)"):
            loss(make_batch())

    def test_non_finite_batch_raises(self):
        loss, wm, *_ = make_loss()
        before = [p.clone() for p in wm.parameters()]
        batch = make_batch()
        batch["next", "observation"][1, 2, 0] = float("nan")
        with pytest.raises(ValueError, match="non-finite"):
            loss(batch)
        assert all(torch.equal(a, b) for a, b in zip(before, wm.parameters(), strict=True))

    def test_non_finite_world_model_raises_floating_point_error(self):
        loss, wm, *_ = make_loss()
        with torch.no_grad():
            wm.posterior.obs_rnn_to_post_projector[0].weight[0, 0] = float("nan")
        with pytest.raises(FloatingPointError, match="posterior features are non-finite"):
            loss(make_batch())

    def test_mismatched_linn_raises(self):
        wm = DMWMWorldModel((5,), 2, **SIZES)
        with pytest.raises(ValueError, match="features"):
            DMWMLoss(wm, LINN(wm.feature_dim + 1, 2, logic_dim=8, depth=2))
        with pytest.raises(ValueError, match="actions"):
            DMWMLoss(wm, LINN(wm.feature_dim, 3, logic_dim=8, depth=2))

    def test_mismatched_actor_raises(self):
        wm = DMWMWorldModel((5,), 2, **SIZES)
        linn = LINN(wm.feature_dim, 2, logic_dim=8, depth=2)
        actor = make_actor(Bounded(-1.0, 1.0, (3,)), state_dim=4, belief_dim=16, num_cells=16)
        with pytest.raises(ValueError, match="actor's action has 3 dims but the world model was"):
            DMWMLoss(wm, linn, actor=actor)

    def test_actor_without_a_spec_is_accepted(self):
        # TorchRL's Actor fills a missing spec in as Composite(action=None)
        wm = DMWMWorldModel((5,), 2, **SIZES)
        linn = LINN(wm.feature_dim, 2, logic_dim=8, depth=2)
        net = torch.nn.Linear(4, 2)
        actor = Actor(net, in_keys=["state"])
        assert actor.spec["action"] is None
        assert DMWMLoss(wm, linn, actor=actor).actor is actor


class TestTraining:
    def test_reset_parameters_recursive(self):
        loss, wm, linn, _ = make_loss()
        before = {n: p.clone() for n, p in loss.named_parameters()}
        loss.reset_parameters_recursive()
        changed = [n for n, p in loss.named_parameters() if not torch.equal(p, before[n])]
        assert any(n.startswith("world_model.") for n in changed)
        assert any(n.startswith("linn.") for n in changed)
        # every parameter is re-drawn, each with its module's own init
        assert set(changed) == set(before)
        cross = linn.and_op.cross
        assert cross.out.weight.abs().max() <= 1 / math.sqrt(cross.out.in_features * linn.logic_dim)

    def test_reset_parameters_recursive_bilinear_cross(self):
        wm = DMWMWorldModel((5,), 3, **SIZES)
        linn = LINN(wm.feature_dim, 3, logic_dim=8, depth=2, cross="bilinear")
        loss = DMWMLoss(wm, linn)
        kernel = linn.and_op.cross.weight
        before = kernel.clone()
        loss.reset_parameters_recursive()
        assert not torch.equal(kernel, before) and kernel.abs().max() <= 1 / 8

    def test_optimizers_route_groups(self):
        loss, wm, linn, actor = make_loss()
        optim = DMWMOptimizers(loss)
        parts = {
            "encoder": wm.encoder,
            "prior": wm.prior,
            "decoder": wm.decoder,
            "linn": linn,
            "actor": actor,
        }
        before = {name: [p.clone() for p in m.parameters()] for name, m in parts.items()}
        losses = loss(make_batch())
        # each group's norm is that of its own terms' gradient over its own parameters
        terms = {
            "model": [k for k in losses.keys() if k.startswith("loss_model_")]
            + ["loss_feedback_posterior"],
            "logic": ["loss_logic", "loss_logic_reg"],
            "transition": ["loss_feedback_imagination"],
        }
        params = {
            "model": list(wm.parameters()),
            "logic": list(linn.parameters()),
            "transition": list(wm.transition_parameters()),
        }
        expected = {}
        for group, names in terms.items():
            grads = torch.autograd.grad(
                sum(losses[n] for n in names), params[group], allow_unused=True, retain_graph=True
            )
            expected[group] = torch.linalg.vector_norm(
                torch.stack([torch.linalg.vector_norm(g) for g in grads if g is not None])
            ).item()
        norms = optim.step(losses)
        assert norms == pytest.approx(expected, rel=1e-5)
        assert len(params["model"]) > len(params["transition"]) > 0

        def moved(name):
            return any(
                not torch.equal(a, b)
                for a, b in zip(before[name], parts[name].parameters(), strict=True)
            )

        assert moved("encoder") and moved("prior") and moved("decoder") and moved("linn")
        assert not moved("actor")
        assert all(p.grad is None for p in loss.parameters())

    def test_optimizers_clip_each_group_to_grad_clip(self):
        loss, _, linn, _ = make_loss()
        # SGD at lr 1 without weight decay: each LINN step is minus its clipped gradient
        optim = DMWMOptimizers(
            loss, logic_optimizer="sgd", logic_lr=1.0, logic_weight_decay=0.0, grad_clip=1e-3
        )
        before = torch.nn.utils.parameters_to_vector(linn.parameters()).clone()
        norms = optim.step(loss(make_batch()))
        moved = torch.nn.utils.parameters_to_vector(linn.parameters()) - before
        assert norms["logic"] > 1e-2  # the clip bites
        torch.testing.assert_close(torch.linalg.vector_norm(moved).item(), 1e-3, rtol=1e-3, atol=0)
        # System 1 and the transition feedback alike (they share the prior and GRU: the other
        # group steps at lr 0, so what moves is the group's own clipped gradient)
        for group, other in (("model", "transition"), ("transition", "model")):
            params = optim.params[group]
            optim.optimizers[group] = torch.optim.SGD(params, lr=1.0)
            optim.optimizers[other] = torch.optim.SGD(optim.params[other], lr=0.0)
            before = torch.nn.utils.parameters_to_vector(params).clone()
            norms = optim.step(loss(make_batch()))
            moved = torch.nn.utils.parameters_to_vector(params) - before
            assert norms[group] > 1e-2, group
            torch.testing.assert_close(
                torch.linalg.vector_norm(moved).item(), 1e-3, rtol=1e-3, atol=0
            )

    def test_a_non_finite_gradient_moves_no_parameter(self):
        loss, wm, linn, _ = make_loss()
        optim = DMWMOptimizers(loss)
        losses = loss(make_batch())
        weight = wm.reward_net[-1].weight
        # a finite loss (0) whose gradient is infinite: d sqrt(x) / dx at 0
        losses["loss_model_reward"] = (
            losses["loss_model_reward"] + (weight - weight.detach()).sqrt().sum()
        )
        before = [p.clone() for p in [*wm.parameters(), *linn.parameters()]]
        with pytest.raises(FloatingPointError, match="non-finite gradient norm of model \\(inf\\)"):
            optim.step(losses)
        after = [*wm.parameters(), *linn.parameters()]
        assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))

    def test_optimizers_refuse_losses_they_cannot_step(self):
        loss, *_ = make_loss()
        optim = DMWMOptimizers(loss)
        with pytest.raises(ValueError, match="no loss term requires grad"):
            optim.step(loss(make_batch()).detach())
        other, *_ = make_loss()  # another DMWMLoss: its losses reach none of these parameters
        with pytest.raises(ValueError, match="the 'model' loss does not depend on this"):
            optim.step(other(make_batch()))
        with pytest.raises(TypeError, match="takes the TensorDict a DMWMLoss returns, got dict"):
            optim.step({"loss_model_reco": torch.ones(())})
        for clip in (0.0, -1.0, float("inf")):
            with pytest.raises(ValueError, match="grad_clip must be a finite max norm > 0"):
                DMWMOptimizers(loss, grad_clip=clip)

    @pytest.mark.parametrize(("name", "cls", "lr"), [("sgd", "SGD", 1e-2), ("adam", "Adam", 1e-3)])
    def test_logic_optimizer_choice(self, name, cls, lr):
        loss, _, linn, _ = make_loss()
        optim = DMWMOptimizers(loss, logic_optimizer=name)
        logic = optim.optimizers["logic"]
        assert type(logic).__name__ == cls
        assert logic.param_groups[0]["lr"] == lr
        assert logic.param_groups[0]["weight_decay"] == 1e-5
        assert (
            DMWMOptimizers(loss, logic_optimizer=name, logic_lr=0.5)
            .optimizers["logic"]
            .param_groups[0]["lr"]
            == 0.5
        )
        before = [p.clone() for p in linn.parameters()]
        optim.step(loss(make_batch()))
        assert any(not torch.equal(a, b) for a, b in zip(before, linn.parameters(), strict=True))
        with pytest.raises(ValueError, match="logic_optimizer must be one of"):
            DMWMOptimizers(loss, logic_optimizer="rmsprop")

    @pytest.mark.parametrize("name", ["sgd", "adam"])
    def test_logic_weight_zero_keeps_a_fixed_linn(self, name):
        loss, wm, linn, _ = make_loss(logic_weight=0.0, feedback_imagination_weight=0.0)
        optim = DMWMOptimizers(loss, logic_optimizer=name)  # with LINN weight decay 1e-5
        linn_before = [p.clone() for p in linn.parameters()]
        wm_before = [p.clone() for p in wm.parameters()]
        for _ in range(3):
            losses = loss(make_batch())
            norms = optim.step(losses)
        assert losses["loss_logic"] == 0 and not losses["loss_logic"].requires_grad
        assert set(norms) == {"model"}
        assert all(torch.equal(a, b) for a, b in zip(linn_before, linn.parameters(), strict=True))
        # System 1 still trains, the fixed LINN's feedback included
        assert losses["loss_feedback_posterior"].requires_grad
        assert any(not torch.equal(a, b) for a, b in zip(wm_before, wm.parameters(), strict=True))

    def test_short_optimisation_lowers_every_loss_term(self):
        torch.manual_seed(0)
        loss, wm, linn, _ = make_loss(free_nats=0.0, imagination_horizon=4)
        # a fixed synthetic dataset from a smooth deterministic system
        steps, batch = 8, 16
        actions = torch.rand(batch, steps, 2) * 2 - 1
        obs = torch.zeros(batch, steps, 5)
        x = torch.randn(batch, 5) * 0.5
        for t in range(steps):
            x = 0.9 * x + 0.3 * torch.nn.functional.pad(actions[:, t], (0, 3))
            obs[:, t] = x
        data = TensorDict(
            {
                "action": actions,
                ("next", "observation"): obs,
                ("next", "reward"): obs[..., :1].clone(),
            },
            [batch, steps],
        )
        optim = DMWMOptimizers(loss, model_lr=3e-3)

        def evaluate():
            torch.manual_seed(123)
            with torch.no_grad():
                return {k: v.item() for k, v in loss(data).items() if k.startswith("loss_")}

        first = evaluate()
        for _ in range(120):
            optim.step(loss(data))
        last = evaluate()
        # measured (seed 0): dyn/rep 0.66 -> 0.10, reco 0.97 -> 0.44, reward 0.46 -> 0.09,
        # logic 4.07 -> 2.50, logic_reg 0.53 -> 0.47, feedback 0.67 -> 0.38 / 4.07 -> 2.50
        for key in first:
            assert last[key] < first[key], (key, first[key], last[key])


def test_every_loss_term_is_float32_under_bf16_autocast():
    loss, *_ = make_loss()
    with torch.autocast("cpu", torch.bfloat16):
        out = loss(make_batch())
    dtypes = {k: v.dtype for k, v in out.items() if k.startswith("loss_") or k == "kl"}
    assert set(dtypes.values()) == {torch.float32}, dtypes
