"""The recipes' factories (recipes/utils.py): the deployed policy and env for each default action."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from torchrl.envs.utils import ExplorationType, set_exploration_type

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "recipes"))
import utils  # noqa: E402

CONFIG = Path(__file__).resolve().parent.parent / "recipes" / "config"


def pipeline_config(**filter_overrides):
    cfg = OmegaConf.load(CONFIG / "pipeline.yaml")
    cfg.profile = OmegaConf.load(CONFIG / "profile" / "cpu.yaml")  # base.batch_size reads it
    cfg.base = OmegaConf.load(CONFIG / "base" / "bear.yaml")
    cfg.evaluation.num_envs = 1
    for key, value in filter_overrides.items():
        cfg.filter[key] = value
    return cfg


@pytest.mark.parametrize("kind", ["default", "least_unsafe", "retreat", "escape"])
def test_reject_all_filter_applies_the_configured_default_action(kind):
    cfg = pipeline_config(infeasible_action=kind, gaussian_step=0.5)
    loss = utils.make_base_loss(cfg, 60, 2)
    estimator = utils.make_estimator(cfg)
    estimator.set_calibration_bias(float("inf"))  # every state infeasible
    policy = utils.make_filtered_policy(cfg, loss, estimator)
    env = utils.make_filtered_env(cfg, seed=3)
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        rollout = env.rollout(5, policy)
    assert rollout["next", "cpf", "default_action_used"].all()
    transform = env.transform[-1] if hasattr(env.transform, "__getitem__") else env.transform
    assert transform.fallback_key == {
        "default": None,
        "least_unsafe": ("cpf", "least_unsafe_action"),
        "retreat": ("cpf", "fallback_action"),
        "escape": ("cpf", "fallback_action"),
    }[kind]
    if kind != "default":
        assert transform.fallback_key in rollout.keys(True)
    env.close()


def test_error_unknown_infeasible_action():
    cfg = pipeline_config(infeasible_action="brake")
    with pytest.raises(ValueError, match="filter.infeasible_action must be one of .*'brake'"):
        utils.infeasible_action(cfg)


def test_parallel_evaluation_env_gives_the_serial_results():
    from torchrl.envs import ParallelEnv, SerialEnv

    cfg = pipeline_config()
    cfg.evaluation.num_envs = 2
    serial = utils.make_eval_env(cfg, seed=5)
    cfg.evaluation.parallel = True
    parallel = utils.make_eval_env(cfg, seed=5)
    assert isinstance(serial, SerialEnv) and isinstance(parallel, ParallelEnv)
    torch.manual_seed(0)
    actions = torch.rand(20, 2, 2) * 2 - 1
    out = []
    for env in (serial, parallel):
        td = env.reset()
        rewards = []
        for a in actions:
            td["action"] = a
            td = env.step(td)
            rewards.append(td["next", "reward"])
            td = td["next"]
        out.append(torch.stack(rewards))
        env.close()
    assert torch.equal(out[0], out[1])


@pytest.mark.parametrize("task, sizes", [("PointGoal1", [16]), ("PointGoal2", [16, 16])])
def test_make_estimator_has_one_max_head_per_named_component(task, sizes):
    cfg = pipeline_config()
    cfg.task = task
    estimator = utils.make_estimator(cfg)
    assert estimator.heads == "max" and estimator.component_sizes == sizes
    assert estimator.num_heads == len(sizes)
    layout = utils.task_layout(task)
    observation = torch.rand(4, estimator.obs_dim)
    expected = torch.stack(
        [observation[:, layout[name]].max(-1).values - cfg.estimator.margin
         for name in utils.task_defaults(task).safety_components], -1)
    torch.testing.assert_close(estimator.target_margins(observation), expected)


def test_eval_env_has_no_more_rows_than_episodes():
    cfg = pipeline_config()
    cfg.evaluation.num_envs = 3
    for episodes, rows in ((None, 3), (2, 2), (20, 3)):
        env = utils.make_eval_env(cfg, seed=0, episodes=episodes)
        assert env.batch_size == torch.Size([rows])  # (never started: nothing to close)
    assert utils.make_eval_env(cfg, seed=0, episodes=1).batch_size.numel() <= 1  # one env
    assert utils.make_filtered_env(cfg, seed=0, episodes=2).batch_size == torch.Size([2])


@pytest.mark.parametrize("profile, batch", [("paper", 512), ("cpu", 128), ("demo", 128)])
def test_every_base_takes_its_batch_size_from_the_profile(profile, batch):
    for base in ("bcq", "bcql", "bear", "bearl", "caps"):
        cfg = OmegaConf.create({"profile": OmegaConf.load(CONFIG / "profile" / f"{profile}.yaml"),
                                "base": OmegaConf.load(CONFIG / "base" / f"{base}.yaml")})
        assert cfg.base.batch_size == batch, (profile, base)


@pytest.mark.parametrize(
    "base, scale, nets", [("bcq", 1.0, 2), ("bear", 1.0, 4), ("bcql", 0.1, 4), ("bearl", 0.1, 4)]
)
def test_lagrangian_bases_have_osrl_reward_scale_and_critics(base, scale, nets):
    """OSRL's BCQL/BEARL: rewards x 0.1, num_q = 2 double critics (4 nets), BCQL acting on one
    sample; BCQ: twin critics."""
    cfg = pipeline_config()
    cfg.base = OmegaConf.load(CONFIG / "base" / f"{base}.yaml")
    cfg.base.hidden_sizes, cfg.base.vae_hidden_size = [8], 8
    loss = utils.make_base_loss(cfg, 6, 2)
    assert loss.reward_scale == scale
    assert loss.qvalue_network.num_nets == nets
    if base.startswith("bcq"):  # OSRL's BCQL acts with one decoded sample; BCQ scores 10
        assert loss.actor.num_samples == (1 if base == "bcql" else 10)
    if loss.lagrangian:
        assert loss.cost_qvalue_network.num_nets == nets


def test_per_delta_stages_do_not_depend_on_the_other_deltas_asked_for():
    import evaluate
    import finetune

    cfg = pipeline_config()
    cfg.task, cfg.seed = "PointGoal1", 0
    one = cfg.copy()
    one.calibration.deltas = [0.08]
    for spec in (evaluate.evaluation_rows_spec, finetune.finetune_spec):
        assert spec(cfg) == spec(one)  # a deltas=[0.08] run reuses the 3-delta run's stages
        other = cfg.copy()
        other.calibration.xi = float(cfg.calibration.xi) * 2
        assert spec(other) != spec(cfg)  # every other calibration setting still counts


def test_finetune_spec_holds_what_the_fine_tune_depends_on():
    """BP's objective uses the filter's candidates and its checkpoint is picked by a filtered
    evaluation: a changed filter or pick setting is another fine-tune."""
    import finetune

    cfg = pipeline_config()
    cfg.task, cfg.seed = "PointGoal1", 0
    cfg.finetune.eval_episodes, cfg.evaluation.num_envs = 4, 10
    for section, key, value in [("filter", "gaussian_step", 0.08),
                                ("filter", "infeasible_action", "default"),
                                ("evaluation", "seed", 7), ("evaluation", "num_envs", 3),
                                ("evaluation", "exploration", "deterministic")]:
        other = cfg.copy()
        other[section][key] = value
        assert finetune.finetune_spec(other) != finetune.finetune_spec(cfg), (section, key)
    # the pick runs finetune.eval_episodes episodes on at most that many envs: the row's
    # episode count and envs beyond those episodes change nothing, nor does a ParallelEnv
    for section, key, value in [("evaluation", "episodes", 40), ("evaluation", "num_envs", 6),
                                ("evaluation", "parallel",
                                 not bool(cfg.evaluation.get("parallel", False)))]:
        same = cfg.copy()
        same[section][key] = value
        assert finetune.finetune_spec(same) == finetune.finetune_spec(cfg), (section, key)


def test_bp_recalibration_keeps_the_reject_above_floor():
    """finetune.recalibrate: the PT calibration's floor on the bias holds for BP too (brute
    force: the floor is the smallest bias whose accepted set excludes readings above the cap)."""
    import finetune
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from torchrl_cpf.objectives.posterior_calibrator import PosteriorCalibrator

    class FixedMargin(torch.nn.Module):  # d = observation[0]: margins chosen by hand
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("calibration_bias", torch.zeros(()))

        def forward(self, observation, action):  # noqa: ANN001, ANN201
            return observation[..., :1]

    from tensordict.nn import TensorDictModule
    module = TensorDictModule(FixedMargin(), ["observation", "action"], ["unsafe_logit"])
    module.calibration_bias = module.module.calibration_bias
    margins = torch.linspace(-0.3, 0.1, 400)
    costs = (margins > 0.05).float()  # only the very top is unsafe: calibration goes low
    data = TensorDict({"observation": margins[:, None], "action": torch.zeros(400, 1),
                       ("next", "cost"): costs[:, None]}, [400])
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(400))
    buffer.extend(data)
    calibrator = PosteriorCalibrator(module, buffer, epsilon=0.0, w_bar=1.0, xi=0.001)
    cfg = pipeline_config()
    cfg.finetune.delta = 0.5
    unconstrained = calibrator.calibrate(0.5)
    floor = utils.calibration_min_bias(cfg)
    assert unconstrained.bias < floor  # the case the floor exists for
    cert = finetune.recalibrate(calibrator, cfg)
    assert cert.bias >= floor
    accepted = margins + cert.bias <= 0
    assert not bool((margins[accepted] > -floor).any())  # nothing above the cap accepted
    cfg.calibration.reject_above = None  # no cap: the unconstrained optimum
    assert finetune.recalibrate(calibrator, cfg).bias == unconstrained.bias


def unfiltered_evaluation(tmp_path, monkeypatch, actor: torch.nn.Module):  # noqa: ANN201
    """``(evaluate module, cfg, calls)``: ``evaluate.evaluation_rows`` of an unfiltered base
    whose actor is ``actor``, with the env and the episodes faked (each run appends to
    ``calls``) and the artefacts under ``tmp_path``."""
    import evaluate

    cfg = pipeline_config()
    cfg.artifacts = str(tmp_path)
    cfg.evaluation.filtered = False
    cfg.evaluation.episodes = 1

    class Base:
        pass

    Base.actor = actor

    class Results:
        def summary(self, task, delta):
            return {"reward_return": 1.0, "cost_return": 0.0}

    calls = []
    monkeypatch.setattr(evaluate, "load_base", lambda cfg: (Base(), None))
    monkeypatch.setattr(evaluate, "make_eval_env", lambda cfg, episodes: type(
        "Env", (), {"close": lambda self: None})())
    monkeypatch.setattr(evaluate, "evaluate_policy", lambda *a, **k: calls.append(a) or Results())
    return evaluate, cfg, calls


def test_unfiltered_evaluation_needs_no_estimator(tmp_path, monkeypatch):
    # `recipes/evaluate.py evaluation.filtered=false` evaluates the base alone: it must not
    # look for a trained estimator or calibrate one (it failed with "no trained estimator").
    class Actor(torch.nn.Module):
        pass

    evaluate, cfg, calls = unfiltered_evaluation(tmp_path, monkeypatch, Actor())
    for name in ("load_estimator", "calibrated_biases"):
        monkeypatch.setattr(evaluate, name, lambda *a, _n=name: pytest.fail(f"{_n} called"))
    rows = evaluate.evaluation_rows(cfg)
    assert sorted(r["delta"] for r in rows) == sorted(cfg.calibration.deltas)
    assert {r["method"] for r in rows} == {"BEAR"} and len(calls) == 1  # one run for all deltas
    assert all(r["bias"] is None for r in rows)


@pytest.mark.parametrize("base", ["cdt", "caps"])
def test_train_base_hands_cdt_and_caps_to_their_recipes(base, monkeypatch):
    from hydra import compose, initialize_config_dir

    import train_base
    recipe = __import__(f"train_{base}")
    calls = []
    monkeypatch.setattr(recipe, f"train_{base}", lambda cfg: calls.append(cfg.base.name) or 1.5)
    with initialize_config_dir(str(CONFIG), version_base="1.3"):
        cfg = compose("pipeline", overrides=[f"base={base}", "task=PointGoal1", "profile=demo"])
    assert train_base.train_base(cfg) == 1.5
    assert calls == [base]


def test_certificates_belong_to_the_estimator_weights(tmp_path, monkeypatch, capsys):
    # The calibration cache is keyed by config; an estimator retrained under the same config
    # must not be deployed with the old weights' biases.
    import fcntl
    import warnings

    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    cfg = pipeline_config()
    cfg.artifacts = str(tmp_path)
    cfg.calibration.deltas = [0.04, 0.08]
    torch.manual_seed(0)
    estimator = utils.make_estimator(cfg)
    n = 512
    data = TensorDict({"observation": torch.rand(n, 60), "action": torch.rand(n, 2) * 2 - 1,
                       ("next", "cost"): (torch.rand(n, 1) < 0.2).float()}, [n])
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(n))
    buffer.extend(data)
    monkeypatch.setattr(utils, "ensure_dataset", lambda cfg: None)
    monkeypatch.setattr(utils, "read_dsrl_hdf5", lambda path, task: buffer)
    real = utils.make_calibrator
    calls = []

    def counted(*args):  # noqa: ANN002, ANN202
        # calibration runs under the calibration stage's lock (concurrent runs share the cache)
        lock = utils.stage_dir(cfg, "calibration", utils.calibration_spec(cfg)) / ".lock"
        with open(lock, "a") as other, pytest.raises(BlockingIOError):
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
        calls.append(1)
        return real(*args)

    monkeypatch.setattr(utils, "make_calibrator", counted)

    def biases(certificates: dict) -> dict:
        return {delta: cert["bias"] for delta, cert in certificates.items()}

    def fresh(delta: float) -> float:  # an independent calibration of the current weights
        return utils.calibrate_with_floor(real(cfg, estimator, buffer), cfg, delta).bias

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        first = utils.calibrated_biases(cfg, estimator)
        estimator.calibration_bias.fill_(first[0.04]["bias"])  # deploying does not invalidate
        assert biases(utils.calibrated_biases(cfg, estimator)) == biases(first)
        assert len(calls) == 1
        assert first[0.04]["bias"] == fresh(0.04)
        with torch.no_grad():  # "retrained" under the same config
            for parameter in estimator.parameters():
                parameter.add_(0.2 * torch.randn_like(parameter))
        capsys.readouterr()
        retrained = utils.calibrated_biases(cfg, estimator)
        assert len(calls) == 2 and "other estimator weights" in capsys.readouterr().out
        assert [retrained[d]["bias"] for d in (0.04, 0.08)] == [fresh(0.04), fresh(0.08)]
        assert retrained[0.08]["bias"] != first[0.08]["bias"]
        assert biases(utils.calibrated_biases(cfg, estimator)) == biases(retrained)
        assert len(calls) == 2


def test_cached_evaluation_rows_belong_to_the_weights(tmp_path, monkeypatch, capsys):
    # A row made with a base retrained under the same config is evaluated again; a row from
    # before the fingerprints (none recorded) is kept.
    import json

    actor = torch.nn.Linear(3, 2)
    evaluate, cfg, calls = unfiltered_evaluation(tmp_path, monkeypatch, actor)
    cfg.calibration.deltas = [0.04]
    first = evaluate.evaluation_rows(cfg)
    assert len(calls) == 1 and first[0]["base_fingerprint"]
    assert evaluate.evaluation_rows(cfg) == first and len(calls) == 1  # cached
    with torch.no_grad():  # "retrained"
        actor.weight.add_(1.0)
    capsys.readouterr()
    again = evaluate.evaluation_rows(cfg)
    assert len(calls) == 2 and "made with other weights" in capsys.readouterr().out
    assert again[0]["base_fingerprint"] != first[0]["base_fingerprint"]
    (path,) = (tmp_path / "evaluation").glob("*/rows/*.json")
    legacy = json.loads(path.read_text())
    del legacy["base_fingerprint"]
    path.write_text(json.dumps(legacy))
    with torch.no_grad():
        actor.weight.add_(1.0)
    assert evaluate.evaluation_rows(cfg)[0] == legacy and len(calls) == 2


def test_bear_dual_variable_takes_osrl_plain_step():
    # OSRL's BEARL: log_alpha += alpha_lr * exp(log_alpha) * mean(MMD - threshold); the other
    # parameters by Adam. base.alpha_lr=null puts log_alpha in the Adam too (sessions 1-22).
    import math

    from tensordict import TensorDict

    torch.manual_seed(0)
    cfg = pipeline_config()
    assert cfg.base.alpha_lr is None  # the default: log_alpha in the Adam (Table I's setting)
    cfg.base.alpha_lr = 1e-3  # OSRL's
    loss = utils.make_base_loss(cfg, 60, 2)
    adam, sgd = utils.make_base_optimizers(cfg, loss)
    assert isinstance(adam, torch.optim.Adam) and isinstance(sgd, torch.optim.SGD)
    assert all(p is not loss.log_alpha for group in adam.param_groups for p in group["params"])
    n = 64
    batch = TensorDict({"observation": torch.randn(n, 60), "action": torch.rand(n, 2) * 2 - 1,
                        ("next", "observation"): torch.randn(n, 60),
                        ("next", "reward"): torch.rand(n, 1),
                        ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
                        ("next", "cost"): torch.zeros(n, 1)}, [n])
    with torch.no_grad():
        loss.log_alpha.fill_(0.3)
    out = loss(batch)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    for optimizer in (adam, sgd):
        optimizer.zero_grad(set_to_none=True)
    total.backward()
    for optimizer in (adam, sgd):
        optimizer.step()
    violation = float(out["mmd"]) - loss.mmd_threshold
    assert abs(violation) > 1e-3  # the step is not trivially zero
    assert float(loss.log_alpha) == pytest.approx(0.3 + 1e-3 * math.exp(0.3) * violation,
                                                  abs=1e-6)
    cfg.base.alpha_lr = None
    (single,) = utils.make_base_optimizers(cfg, loss)
    assert any(p is loss.log_alpha for group in single.param_groups for p in group["params"])
    cfg.base = OmegaConf.load(CONFIG / "base" / "bcq.yaml")
    assert len(utils.make_base_optimizers(cfg, utils.make_base_loss(cfg, 60, 2))) == 1


def test_bear_with_alpha_in_adam_keeps_its_old_stage_hash():
    # base.alpha_lr=null (the default) is the setting of sessions 1-22: its artefacts keep
    # their stage directory (the key did not exist then); OSRL's step is another stage.
    cfg = pipeline_config()
    cfg.base.alpha_lr = 1e-3
    new = utils.base_spec(cfg)
    cfg.base.alpha_lr = None
    old = utils.base_spec(cfg)
    assert "alpha_lr" not in old["base"] and new["base"]["alpha_lr"] == 1e-3
    del cfg.base["alpha_lr"]
    assert utils.base_spec(cfg) == old


@pytest.mark.parametrize("name", ["bcq", "bcql", "bear", "bearl"])
def test_base_matmul_dtype_bfloat16_products_and_hash(name):
    # base.matmul_dtype=null (the default) is the float32 setting of sessions 1-23: its
    # artefacts keep their stage hash; bfloat16 runs the same weights in bfloat16 products
    cfg = pipeline_config()
    cfg.base = OmegaConf.load(CONFIG / "base" / f"{name}.yaml")
    cfg.base.batch_size = 8
    assert cfg.base.matmul_dtype is None
    old = utils.base_spec(cfg)
    assert "matmul_dtype" not in old["base"]
    del cfg.base["matmul_dtype"]
    assert utils.base_spec(cfg) == old
    torch.manual_seed(0)
    full = utils.make_base_loss(cfg, 60, 2)
    cfg.base.matmul_dtype = "bfloat16"
    assert utils.base_spec(cfg)["base"]["matmul_dtype"] == "bfloat16"
    reduced = utils.make_base_loss(cfg, 60, 2)
    reduced.load_state_dict(full.state_dict())
    from tensordict import TensorDict

    td = TensorDict({"observation": torch.randn(32, 60)}, [32])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        a = full.actor(td.clone())["action"]
        b = reduced.actor(td.clone())["action"]
    assert not torch.equal(a, b)  # the products did run in bfloat16
    torch.testing.assert_close(b, a, atol=0.05, rtol=0)  # ... on the same weights
    # the trained policy is deployed (load_base) with float32 products
    deployed = utils.make_base_loss(cfg, 60, 2, deploy=True)
    deployed.load_state_dict(reduced.state_dict())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(deployed.actor(td.clone())["action"], a)


def test_error_unknown_base_matmul_dtype():
    cfg = pipeline_config()
    cfg.base.matmul_dtype = "float16"
    with pytest.raises(ValueError, match=r"base.matmul_dtype must be null \(float32 products\) "
                                         r"or bfloat16, got 'float16'"):
        utils.make_base_loss(cfg, 60, 2)


def test_load_base_deploys_a_bfloat16_trained_policy_with_float32_products(monkeypatch):
    cfg = pipeline_config()
    cfg.base.matmul_dtype = "bfloat16"
    trained = utils.make_base_loss(cfg, 60, 2)
    monkeypatch.setattr(utils, "stage_checkpoint",
                        lambda *args, **kwargs: {"state": {"loss": trained.state_dict()}})
    loss, _ = utils.load_base(cfg)
    dtypes = {m.matmul_dtype for m in loss.actor.modules() if hasattr(m, "matmul_dtype")}
    assert dtypes == {None}
    assert all(torch.equal(a, b) for a, b in zip(loss.state_dict().values(),
                                                 trained.state_dict().values()))


def test_filter_options_give_each_grid_its_own_first_round():
    cfg = pipeline_config()
    bear, bcq = utils.filter_options(cfg, latent=False), utils.filter_options(cfg, latent=True)
    assert bear["draws_per_round"] == tuple(cfg.filter.draws_per_round)
    assert bear["accept_rate_samples"] == cfg.filter.accept_rate_samples
    assert bcq["draws_per_round"] == tuple(cfg.filter.latent_draws_per_round)
    assert bcq["accept_rate_samples"] == cfg.filter.latent_accept_rate_samples
    # a candidate of the latent grid is decoded: its first round is the smaller one
    assert bcq["draws_per_round"][0] < bear["draws_per_round"][0]
    # the BCQ policy the pipeline deploys is built with them
    cfg.base = OmegaConf.load(CONFIG / "base" / "bcq.yaml")
    policy = utils.make_filtered_policy(cfg, utils.make_base_loss(cfg, 60, 2),
                                        utils.make_estimator(cfg))
    filt = policy[0] if hasattr(policy, "__getitem__") else policy
    assert filt.draws_per_round == bcq["draws_per_round"]
    assert filt.accept_rate_samples == bcq["accept_rate_samples"]
    assert filt.candidates.native is True  # filter.native: the kernel for its candidates too
    cfg.filter.native = False
    eager = utils.make_filtered_policy(cfg, utils.make_base_loss(cfg, 60, 2),
                                       utils.make_estimator(cfg))
    eager = eager[0] if hasattr(eager, "__getitem__") else eager
    assert eager.candidates.native is False and eager.native is False


def test_filter_options_fall_back_without_the_latent_keys():
    cfg = pipeline_config()
    del cfg.filter["latent_draws_per_round"], cfg.filter["latent_accept_rate_samples"]
    options = utils.filter_options(cfg, latent=True)
    assert "draws_per_round" not in options  # CPFFilter's own default
    assert options["accept_rate_samples"] == cfg.filter.accept_rate_samples


def test_error_bad_latent_draws_per_round():
    cfg = pipeline_config(latent_draws_per_round=[0, 256])
    cfg.base = OmegaConf.load(CONFIG / "base" / "bcq.yaml")
    with pytest.raises(ValueError, match="draws_per_round"):
        utils.make_filtered_policy(cfg, utils.make_base_loss(cfg, 60, 2), utils.make_estimator(cfg))
