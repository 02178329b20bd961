"""The SAC knobs of the scale sweep: n-step returns, wider critics, bfloat16 networks."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from train import sac
from train.sac.networks import make_networks
from train.sac.replay import EnvMajorReplay, Transition, _n_step
from train.toy_envs import PointMassEnv


def _steps(reward, discount, truncation) -> Transition:
    """Consecutive one-step transitions of one env; observation t is [t], next [t + 1]."""
    n = len(reward)
    t = jnp.arange(n, dtype=jnp.float32)[:, None]
    return Transition(
        observation=t, action=t * 10, reward=jnp.array(reward, jnp.float32),
        discount=jnp.array(discount, jnp.float32), next_observation=t + 1,
        extras={"state_extras": {"truncation": jnp.array(truncation, jnp.float32)},
                "policy_extras": {}})


def test_n_step_sums_rewards_and_stops_at_an_episode_end():
    full = _n_step(_steps([1.0, 2.0, 4.0], [1, 1, 1], [0, 0, 0]), 0.5)
    assert float(full.reward) == 1 + 0.5 * 2 + 0.25 * 4
    assert float(full.discount) == 0.25  # the critic's gamma makes it gamma**3
    assert float(full.next_observation[0]) == 3 and float(full.observation[0]) == 0
    assert float(full.action[0]) == 0
    # A terminal at step 1: its reward counts, nothing after it; no bootstrap.
    term = _n_step(_steps([1.0, 2.0, 4.0], [1, 0, 1], [0, 0, 0]), 0.5)
    assert float(term.reward) == 1 + 0.5 * 2 and float(term.discount) == 0
    assert float(term.next_observation[0]) == 2
    # A time limit at step 0: a one-step sample, flagged truncated (masked by the loss).
    trunc = _n_step(_steps([1.0, 2.0, 4.0], [1, 1, 1], [1, 0, 0]), 0.5)
    assert float(trunc.reward) == 1 and float(trunc.extras["state_extras"]["truncation"]) == 1
    assert float(trunc.next_observation[0]) == 1 and float(trunc.discount) == 1


@pytest.mark.parametrize("inserts", [3, 9])  # part full; wrapped around the ring
def test_n_step_samples_read_consecutive_stored_rows_of_one_env(inserts):
    rows, envs, n = 6, 2, 3
    proto = _steps([0.0], [1], [0])
    dummy = jax.tree.map(lambda x: x[0], proto)
    flat, unravel = ravel_pytree(dummy)
    replay = EnvMajorReplay(rows=rows, num_envs=envs, width=int(flat.shape[0]), batch_size=8,
                            updates=3, unravel=unravel, n_step=n, discounting=0.1)
    state = replay.init()
    for t in range(inserts):
        # Observation: the step; action and reward: step + 1000 * env.
        e = jnp.arange(envs, dtype=jnp.float32)
        state = replay.insert(state, Transition(
            observation=jnp.stack([e * 0 + t], -1), action=(e * 1000 + t)[:, None],
            reward=e * 1000 + t, discount=jnp.ones(envs),
            next_observation=jnp.stack([e * 0 + t + 1], -1),
            extras={"state_extras": {"truncation": jnp.zeros(envs)}, "policy_extras": {}}))
    batch = replay.sample(state, jax.random.PRNGKey(0))
    oldest = max(0, inserts - rows)
    starts = np.asarray(batch.observation[..., 0]).ravel()
    acts = np.asarray(batch.action[..., 0]).ravel()
    env = np.round((acts - starts) / 1000)
    # Every sample starts at a stored step with n - 1 stored steps after it...
    assert starts.min() >= oldest and starts.max() <= inserts - n
    # ... and folds in exactly that env's next steps.
    want = sum(0.1 ** j * (env * 1000 + starts + j) for j in range(n))
    np.testing.assert_allclose(np.asarray(batch.reward).ravel(), want, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(batch.next_observation[..., 0]).ravel(),
                               starts + n)


def test_wider_critic_and_bfloat16_networks():
    env = PointMassEnv()
    cfg = dataclasses.replace(sac.tiny_preset(), hidden_sizes=(16, 16),
                              critic_hidden_sizes=(32, 32, 32))
    nets = make_networks(env.observation_size, env.action_size, cfg)
    q = nets.q_network.init(jax.random.PRNGKey(0))
    p = nets.policy_network.init(jax.random.PRNGKey(1))
    q_widths = {x.shape[-1] for x in jax.tree.leaves(q) if x.ndim == 2}
    p_widths = {x.shape[-1] for x in jax.tree.leaves(p) if x.ndim == 2}
    assert q_widths == {32, 1} and 16 in p_widths and 32 not in p_widths
    bf = make_networks(env.observation_size, env.action_size,
                       dataclasses.replace(cfg, network_dtype="bfloat16"))
    from train.sac.networks import init_normalizer

    norm = init_normalizer(env.observation_size)
    obs = jax.random.normal(jax.random.PRNGKey(2), (5, env.observation_size))
    act = jnp.tanh(jax.random.normal(jax.random.PRNGKey(3), (5, env.action_size)))
    q32 = nets.q_network.apply(norm, q, obs, act)
    q16 = bf.q_network.apply(norm, q, obs, act)
    assert q16.dtype == jnp.float32 and q32.dtype == jnp.float32
    assert not np.array_equal(np.asarray(q16), np.asarray(q32))  # really computed in bf16
    np.testing.assert_allclose(np.asarray(q16), np.asarray(q32), atol=0.05, rtol=0.05)
    # Gradients reach the float32 weights as float32.
    g = jax.grad(lambda w: jnp.sum(bf.q_network.apply(norm, w, obs, act)))(q)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(g))


def test_knobs_are_validated_and_train_together():
    base = sac.tiny_preset()
    for bad, match in (({"n_step": 0}, "n_step"), ({"network_dtype": "float16"}, "network_dtype"),
                       ({"critic_hidden_sizes": ()}, "critic_hidden_sizes")):
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(base, **bad).validate()
    cfg = dataclasses.replace(base, n_step=3, network_dtype="bfloat16",
                              critic_hidden_sizes=(32, 32), num_timesteps=256)
    result = sac.train(PointMassEnv(), cfg, verbose=False)
    last = result.history[-1]
    assert result.env_steps >= 256 and np.isfinite(last["loss/critic"])


@pytest.mark.parametrize("n_step,warm", [(1, 4), (3, 2)])
def test_no_n_step_sgd_before_n_rows_are_stored(n_step, warm):
    """min_replay_size is met after one row here; n-step SGD waits for n rows."""
    env = PointMassEnv()
    cfg = dataclasses.replace(sac.tiny_preset(), num_envs=4, batch_size=4, num_timesteps=16,
                              num_evals=1, min_replay_size=4, n_step=n_step)
    trainer = sac.make_trainer(env, cfg)
    state = trainer.init(jax.random.PRNGKey(0), None)
    _, m = trainer.epoch(state, None)
    assert trainer.steps_per_epoch == 4 and int(m["warm_steps"]) == warm


def test_fine_tune_source_with_other_critic_width_is_refused(tmp_path):
    from common import io
    from train import run_dir as rd
    from train.sac.checkpoint import _check_init_from

    env = PointMassEnv()
    source = dataclasses.replace(sac.tiny_preset(), critic_hidden_sizes=None)
    io.write_json(tmp_path / rd.CONFIG_FILE, {
        "observation_size": env.observation_size, "action_size": env.action_size,
        "sac": dataclasses.asdict(source)})
    _check_init_from(tmp_path, source, env)  # the same networks: fine
    with pytest.raises(rd.RunDirError, match="critic_hidden_sizes"):
        _check_init_from(tmp_path, dataclasses.replace(source, critic_hidden_sizes=(32, 32)),
                         env)


def test_guided_exploration_hands_over_from_the_guide_and_anneals_away():
    """Each guided episode starts with the guide's actions for 1..T steps, then the
    policy's; once guide_until steps are collected no new episode is guided."""
    env = PointMassEnv()
    ones = jnp.ones((env.action_size,), jnp.float32)
    cfg = dataclasses.replace(sac.tiny_preset(), num_envs=4, batch_size=4, num_timesteps=64,
                              num_evals=1, episode_length=8, guide_fraction=1.0,
                              guide_until=10_000, guide_noise=0.0, max_replay_size=64)
    with pytest.raises(ValueError, match="guide_fraction=1.0 needs a guide"):
        sac.make_trainer(env, cfg)
    with pytest.raises(ValueError, match="guide_fraction"):
        dataclasses.replace(cfg, guide_fraction=1.5).validate()
    trainer = sac.make_trainer(env, cfg, guide=lambda state: ones)
    state = trainer.init(jax.random.PRNGKey(3), None)
    first = np.asarray(state.guide)
    assert np.all((first >= 1) & (first <= 8)) and len(set(first.tolist())) > 1
    state, m = trainer.epoch(state, None)
    assert 0.0 < float(m["train/guided"]) < 1.0
    stored = jax.vmap(jax.vmap(trainer.replay.unravel))(state.replay.data[:8])
    guided = np.all(np.asarray(stored.action) == 1.0, axis=-1)  # [t, env]
    expect = np.arange(8)[:, None] < first[None, :]
    np.testing.assert_array_equal(guided, expect)
    # Annealed away: with guide_until already passed, no new episode is guided.
    late = dataclasses.replace(cfg, guide_until=1)
    trainer = sac.make_trainer(env, late, guide=lambda state: ones)
    state = trainer.init(jax.random.PRNGKey(3), None)
    state, _ = trainer.epoch(state, None)
    assert int(np.sum(state.guide)) == 0


def _fake_networks(q_best: jax.Array):
    """Real policy network; a critic whose Q(s, a) = -|a - q_best|^2 (two heads)."""
    nets = make_networks(4, 2, dataclasses.replace(sac.tiny_preset(), hidden_sizes=(8,)))

    def q_apply(_norm, _params, obs, action):
        q = -jnp.sum((action - q_best) ** 2, axis=-1, keepdims=True)
        return jnp.concatenate([q, q], axis=-1)

    return dataclasses.replace(nets, q_network=dataclasses.replace(nets.q_network,
                                                                   apply=q_apply))


def _batch(demo, guided) -> Transition:
    n = len(guided)
    return Transition(
        observation=jnp.linspace(-1, 1, n * 4).reshape(n, 4), action=jnp.asarray(demo),
        reward=jnp.zeros(n), discount=jnp.ones(n), next_observation=jnp.zeros((n, 4)),
        extras={"state_extras": {"truncation": jnp.zeros(n),
                                 "guided": jnp.asarray(guided, jnp.float32)},
                "policy_extras": {}})


def test_q_filtered_cloning_pulls_the_mean_action_to_the_guide_only_where_q_prefers_it():
    from train.sac.losses import clone_term
    from train.sac.networks import init_normalizer

    norm = init_normalizer(4)
    demo = jnp.full((6, 2), 0.8)
    # The critic prefers the guide's action: the term is positive on guided rows only,
    # and its gradient moves the policy's mean action towards the guide's.
    nets = _fake_networks(jnp.array([0.8, 0.8]))
    params = nets.policy_network.init(jax.random.PRNGKey(0))
    mean = lambda p: nets.parametric_action_distribution.mode(  # noqa: E731
        nets.policy_network.apply(norm, p, _batch(demo, [1] * 6).observation))
    term = lambda p, g: clone_term(nets, p, norm, None, _batch(demo, g))[0]  # noqa: E731
    assert float(term(params, [0] * 6)) == 0.0  # no guided transition, nothing to clone
    assert float(term(params, [1, 0, 0, 0, 0, 0])) > 0.0
    grad = jax.grad(term)(params, [1] * 6)
    stepped = jax.tree.map(lambda p, g: p - 0.5 * g, params, grad)
    before = float(jnp.mean(jnp.abs(mean(params) - demo)))
    assert float(jnp.mean(jnp.abs(mean(stepped) - demo))) < before
    # The critic prefers the policy's own action (Q peaks at it): nothing is cloned.
    own = mean(params)[0]
    nets_own = _fake_networks(own)
    one = _batch(jnp.full((1, 2), 0.8), [1])
    value, aux = clone_term(nets_own, params, norm, None, one)
    assert float(value) == 0.0 and float(aux["clone/kept"]) == 0.0
    # Without the filter every guided transition is cloned.
    value, aux = clone_term(nets_own, params, norm, None, one, q_filter=False)
    assert float(value) > 0.0 and float(aux["clone/kept"]) == 1.0


def test_cloning_the_guide_brings_the_policy_closer_to_it():
    """Same run, same guide, clone weight 0 vs 5: the cloned policy's deterministic
    actions end nearer the guide's; a clone weight without a guide is refused."""
    env = PointMassEnv()

    def steer(obs: jax.Array) -> jax.Array:  # towards the target: near optimal
        return jnp.clip(3.0 * obs[..., 2:4], -1.0, 1.0)

    base = dataclasses.replace(sac.tiny_preset(), num_envs=8, batch_size=32,
                               num_timesteps=1024, num_evals=1, episode_length=16,
                               guide_fraction=1.0, guide_until=10_000, guide_noise=0.0,
                               min_replay_size=64, grad_updates_per_step=4)
    with pytest.raises(ValueError, match="bc_weight=1.0 clones the guide's transitions"):
        dataclasses.replace(base, guide_fraction=0.0, bc_weight=1.0).validate()
    with pytest.raises(ValueError, match="bc_weight must be >= 0"):
        dataclasses.replace(base, bc_weight=-1.0).validate()
    gaps = []
    for w in (0.0, 5.0):
        trainer = sac.make_trainer(env, dataclasses.replace(base, bc_weight=w),
                                   guide=lambda state: steer(state.obs))
        state, m = trainer.epoch(trainer.init(jax.random.PRNGKey(1), None), None)
        # The epoch reports what the clone term did (the filter's kept share).
        assert ("clone/kept" in m) == (w > 0)
        if w:
            assert 0.0 < float(m["clone/kept"]) <= 1.0 and float(m["clone/guided"]) > 0
        flags = jax.vmap(jax.vmap(trainer.replay.unravel))(state.replay.data)
        assert ("guided" in flags.extras["state_extras"]) == (w > 0)  # stored only to clone
        obs = flags.observation.reshape(-1, 4)
        act = trainer.policy_fn(sac.policy_params(state), obs, jax.random.PRNGKey(0), True)
        gaps.append(float(jnp.mean(jnp.abs(act - steer(obs)))))
    assert gaps[1] < 0.75 * gaps[0], gaps


def test_relabelling_clones_the_guide_on_the_policys_own_states():
    """bc_relabel stores the guide's action at every state (no guided episode needed)
    and marks every row for the clone; the cloned policy ends nearer the guide."""
    env = PointMassEnv()

    def steer(obs: jax.Array) -> jax.Array:
        return jnp.clip(3.0 * obs[..., 2:4], -1.0, 1.0)

    base = dataclasses.replace(sac.tiny_preset(), num_envs=8, batch_size=32,
                               num_timesteps=1024, num_evals=1, episode_length=16,
                               min_replay_size=64, grad_updates_per_step=4)
    with pytest.raises(ValueError, match="bc_relabel clones the guide's labels"):
        dataclasses.replace(base, bc_relabel=True).validate()
    with pytest.raises(ValueError, match="needs a guide policy"):
        sac.make_trainer(env, dataclasses.replace(base, bc_weight=1.0, bc_relabel=True))
    gaps = []
    for w in (0.0, 5.0):
        cfg = dataclasses.replace(base, bc_weight=w, bc_relabel=w > 0)
        trainer = sac.make_trainer(env, cfg, guide=lambda state: steer(state.obs))
        state, m = trainer.epoch(trainer.init(jax.random.PRNGKey(1), None), None)
        rows = jax.vmap(jax.vmap(trainer.replay.unravel))(state.replay.data)
        obs = rows.observation.reshape(-1, 4)
        stored = rows.observation[..., 0] != 0  # rows written (obs are never all zero)
        if w:
            extras = rows.extras["state_extras"]
            assert float(m["train/guided"]) == 0.0 and float(m["clone/guided"]) == 1.0
            np.testing.assert_allclose(extras["guide_action"][stored],
                                       steer(rows.observation[stored]), atol=1e-6)
            assert bool(jnp.all(extras["guided"][stored] == 1.0))
        act = trainer.policy_fn(sac.policy_params(state), obs, jax.random.PRNGKey(0), True)
        gaps.append(float(jnp.mean(jnp.abs(act - steer(obs)))))
    assert gaps[1] < 0.75 * gaps[0], gaps


def test_an_n_step_sample_is_guided_when_its_first_action_was():
    steps = _steps([1.0, 2.0, 4.0], [1, 1, 1], [0, 0, 0])
    steps.extras["state_extras"]["guided"] = jnp.array([1.0, 0.0, 0.0])
    assert float(_n_step(steps, 0.5).extras["state_extras"]["guided"]) == 1.0
    steps.extras["state_extras"]["guided"] = jnp.array([0.0, 1.0, 1.0])
    assert float(_n_step(steps, 0.5).extras["state_extras"]["guided"]) == 0.0
    # The guide's label too is the first state's.
    steps.extras["state_extras"]["guide_action"] = jnp.array([[0.1], [0.2], [0.3]])
    first = _n_step(steps, 0.5).extras["state_extras"]["guide_action"]
    np.testing.assert_allclose(first, [0.1])


def test_the_clone_warm_start_trains_the_actor_on_the_guide_alone():
    """While clone_only is set the actor's loss is the unfiltered clone error alone (no
    critic or entropy term); after it SAC's loss plus the filtered clone term; refused
    without a clone weight."""
    from train.sac.losses import CLONE_TARGET_LIMIT, make_losses
    from train.sac.networks import init_normalizer

    norm = init_normalizer(4)
    batch = _batch(jnp.full((6, 2), 1.0), [1, 1, 0, 1, 0, 1])  # a guide at full speed
    key = jax.random.PRNGKey(1)
    warm = {}
    for q_best in (-0.5, 0.3):  # two critics: the warm start must not see either
        nets = _fake_networks(jnp.array([q_best, q_best]))
        params = nets.policy_network.init(jax.random.PRNGKey(0))
        *_, actor = make_losses(nets, reward_scaling=1.0, discounting=0.9, action_size=2,
                                bc_weight=1.0, clone_warm_start=True)
        warm[q_best] = [float(actor(params, norm, None, a, batch, key, True)[0])
                        for a in (0.0, 0.1)]
    assert warm[-0.5] == pytest.approx(warm[0.3])
    # At temperature 0: the error before the squash, to the target pulled inside +-1.
    dist = nets.parametric_action_distribution.create_dist(
        nets.policy_network.apply(norm, params, batch.observation))
    guided = np.array([1, 1, 0, 1, 0, 1], bool)
    err = np.sum((np.asarray(dist.loc) - np.arctanh(CLONE_TARGET_LIMIT)) ** 2, -1)
    assert warm[0.3][0] == pytest.approx(float(err[guided].mean()), rel=1e-5)
    assert warm[0.3][1] == pytest.approx(warm[0.3][0])  # nor does the temperature
    after, aux = actor(params, norm, None, 0.1, batch, key, False)
    assert float(after) != pytest.approx(warm[0.3][1]) and "clone/kept" in aux
    with pytest.raises(ValueError, match="bc_only_until=100 needs bc_weight"):
        dataclasses.replace(sac.tiny_preset(), bc_only_until=100).validate()


def test_cloning_a_saturated_guide_alone_keeps_the_temperature_bounded():
    """A guide at full speed (+-1) cloned alone: a tanh policy at those actions cannot
    reach SAC's target entropy, so a free temperature climbs without end (and the
    critic's targets with it); the warm start holds it at its start."""
    env = PointMassEnv()
    cfg = dataclasses.replace(sac.tiny_preset(), num_envs=8, batch_size=32,
                              num_timesteps=2048, num_evals=1, episode_length=16,
                              guide_fraction=1.0, guide_until=10_000, guide_noise=0.0,
                              min_replay_size=64, grad_updates_per_step=8, bc_weight=1.0,
                              bc_only_until=4096, alpha_learning_rate=3e-3)
    trainer = sac.make_trainer(env, cfg, guide=lambda s: jnp.sign(s.obs[..., 2:4]))
    _, m = trainer.epoch(trainer.init(jax.random.PRNGKey(1), None), None)
    assert float(m["alpha"]) == pytest.approx(cfg.init_alpha), float(m["alpha"])
    assert float(m["critic_loss"]) < 10.0, float(m["critic_loss"])


def _steer(obs: jax.Array) -> jax.Array:
    """A near-optimal guide of the point mass: towards the target, saturated."""
    return jnp.clip(3.0 * obs[..., 2:4], -1.0, 1.0)


def test_offline_pretraining_clones_the_guide_before_rl():
    """pretrain_updates clones the guide offline (DART noise, DAgger rounds on the
    clone's own states) before the first SAC step: the fresh policy's deterministic
    actions end far nearer the guide's, each round reports its loss and its rollouts'
    success, its spread shrinks to the clone's error, and a run without a guide is
    refused."""
    env, steer = PointMassEnv(), _steer
    base = dataclasses.replace(sac.tiny_preset(), num_envs=8, batch_size=64,
                               num_timesteps=256, num_evals=1, episode_length=16,
                               min_replay_size=64, pretrain_updates=300, pretrain_rounds=2,
                               pretrain_episodes=32, pretrain_noise=0.3)
    with pytest.raises(ValueError, match="pretrain_updates=300 needs a guide policy"):
        sac.make_trainer(env, base)
    with pytest.raises(ValueError, match="pretrain_noise must be >= 0"):
        dataclasses.replace(base, pretrain_noise=-0.1).validate()
    with pytest.raises(ValueError, match="pretrain_rounds .* >= 1"):
        dataclasses.replace(base, pretrain_rounds=0).validate()
    obs = jax.random.uniform(jax.random.PRNGKey(3), (512, 4), minval=-1.0, maxval=1.0)
    obs = obs.at[:, 2:].multiply(0.4)  # targets within reach, as the env draws them
    gaps, spreads = [], []
    for updates in (0, 300):
        cfg = dataclasses.replace(base, pretrain_updates=updates)
        trainer = sac.make_trainer(env, cfg, guide=lambda state: steer(state.obs))
        assert (trainer.pretrain is None) == (updates == 0)
        state, rec = sac.run_pretrain(trainer, trainer.init(jax.random.PRNGKey(1), None), None)
        if updates:
            assert len(rec["pretrain/loss"]) == 2 and len(rec["pretrain/rollout_success"]) == 2
            assert rec["pretrain/loss"][-1] < 0.5, rec
        else:
            assert rec == {}
        act = trainer.policy_fn(sac.policy_params(state), obs, jax.random.PRNGKey(0), True)
        gaps.append(float(jnp.mean(jnp.abs(act - steer(obs)))))
        # The spread is fitted too: SAC explores around the clone as widely as it errs.
        norm, params = sac.policy_params(state)
        dist = trainer.networks.parametric_action_distribution.create_dist(
            trainer.networks.policy_network.apply(norm, params, obs))
        spreads.append(float(jnp.mean(dist.scale)))
    assert gaps[1] < 0.3 * gaps[0], gaps
    assert spreads[1] < 0.75 * spreads[0], spreads


def test_the_clone_term_keeps_sampling_the_pretrainings_demonstrations():
    """With bc_weight, the pretraining's labelled states stay in the run's state and
    the clone term samples them beside SAC's loss (reported as clone/demo_loss): an
    epoch of SAC leaves the clone near the guide, and a checkpoint holds the
    demonstrations (a resumed run clones them still)."""
    env, steer = PointMassEnv(), _steer
    cfg = dataclasses.replace(sac.tiny_preset(), num_envs=8, batch_size=64,
                              num_timesteps=512, num_evals=1, episode_length=16,
                              min_replay_size=64, grad_updates_per_step=4, bc_weight=1.0,
                              bc_q_filter=False, pretrain_updates=300, pretrain_rounds=2,
                              pretrain_episodes=32, pretrain_noise=0.3)
    cfg.validate()  # pretraining alone gives the clone term its labels
    trainer = sac.make_trainer(env, cfg, guide=lambda state: steer(state.obs))
    state, _ = sac.run_pretrain(trainer, trainer.init(jax.random.PRNGKey(1), None), None)
    obs, labels = (np.asarray(x) for x in state.demos)  # the epoch donates the state
    assert obs.shape == (2 * 32 * 16, 4)
    np.testing.assert_allclose(labels, steer(obs), atol=1e-6)
    probe = obs[::7]
    state, m = trainer.epoch(state, None)
    assert float(m["clone/demo_loss"]) > 0
    act = trainer.policy_fn(sac.policy_params(state), probe, jax.random.PRNGKey(0), True)
    assert float(jnp.mean(jnp.abs(act - steer(probe)))) < 0.25
    from train.sac.checkpoint import _checkpoint_items
    items = _checkpoint_items(state, with_replay=False)
    np.testing.assert_array_equal(items["train"]["demos"][0], obs)


def test_a_pretrained_run_records_its_clone_before_the_first_step(tmp_path):
    """sac.train pretrains a fresh run before its step-0 evaluation, whose record
    holds each round's loss and rollouts' success (metrics.jsonl, curves and all)."""
    cfg = dataclasses.replace(sac.tiny_preset(), num_envs=8, batch_size=64,
                              num_timesteps=256, num_evals=1, episode_length=16,
                              min_replay_size=64, pretrain_updates=100, pretrain_rounds=2,
                              pretrain_episodes=16)
    result = sac.train(PointMassEnv(), cfg, tmp_path / "run", guide=lambda s: _steer(s.obs),
                       verbose=False)
    first = result.history[0]
    assert first["step"] == 0 and len(first["pretrain/rollout_success"]) == 2
    assert (tmp_path / "run" / "metrics.jsonl").read_text().count("pretrain/loss") == 1
