"""IOMNavExtractor, its modules, and the SB3 policies built on it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from sb3_contrib import RecurrentPPO
from sb3_contrib.common.recurrent.buffers import RecurrentDictRolloutBuffer
from sb3_contrib.common.recurrent.policies import (
    RecurrentActorCriticPolicy,
    RecurrentMultiInputActorCriticPolicy,
)
from sb3_contrib.common.recurrent.type_aliases import RNNStates
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.policies import MultiInputActorCriticPolicy
from torch import nn

import iomnav_sb3  # noqa: F401  (registers the envs)
from iomnav_sb3.policies import (
    OBSTACLE_MEMORIES,
    TARGET_AGGREGATIONS,
    FastSequenceBuffer,
    IOMLstmPolicy,
    IOMMultiInputPolicy,
    IOMNavExtractor,
    PaddedDictRolloutBuffer,
    sequences,
)
from iomnav_sb3.policies import ntma as ntma_module
from iomnav_sb3.policies.actions import categorical_actions, categorical_log_prob_entropy
from iomnav_sb3.policies.geometry import relative_iom, relative_memory
from iomnav_sb3.policies.grid_map import GridMapEncoder
from iomnav_sb3.policies.iom import EgocentricIOMEncoder, IOMEncoder
from iomnav_sb3.policies.layers import log_softmax, softmax
from iomnav_sb3.policies.mean_memory import MeanMemory
from iomnav_sb3.policies.ntma import NTMA
from iomnav_sb3.policies.sequences import LengthBuckets, SequenceBatch
from iomnav_sb3.policies.target_embedding import TargetEmbedding

ENV_ID = "ObjectNav-IOM-v0"
ENV_KWARGS = dict(scenes=["FloorPlan1", "FloorPlan201"])  # two scenes: compiled once, fast resets
VARIANTS = [(o, t) for o in OBSTACLE_MEMORIES for t in TARGET_AGGREGATIONS]


def make_env() -> gym.Env:
    return gym.make(ENV_ID, **ENV_KWARGS)


@pytest.fixture(scope="module")
def env() -> gym.Env:
    return make_env()


@pytest.fixture(scope="module")
def batch(env: gym.Env) -> dict[str, th.Tensor]:
    """32 observations of one episode of random motion (no Done): memories from empty to well filled."""
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    frames = [obs]
    while len(frames) < 32:
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        frames.append(env.reset()[0] if terminated or truncated else obs)
    return {key: th.as_tensor(np.stack([frame[key] for frame in frames])) for key in obs}


def zeros_like(batch: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
    return {key: th.zeros_like(value) for key, value in batch.items()}


@pytest.mark.parametrize(("obstacle_memory", "target_aggregation"), VARIANTS)
def test_every_variant_gives_finite_features(env, batch, obstacle_memory, target_aggregation):
    th.manual_seed(0)
    extractor = IOMNavExtractor(
        env.observation_space, features_dim=48, obstacle_memory=obstacle_memory, target_aggregation=target_aggregation
    )
    for observations in (batch, zeros_like(batch)):
        features = extractor(observations)
        assert features.shape == (32, 48)
        assert th.isfinite(features).all()
        features.sum().backward()
        assert all(th.isfinite(p.grad).all() for p in extractor.parameters() if p.grad is not None)


def test_variants_differ_in_modules(env):
    sizes = {
        variant: sum(p.numel() for p in IOMNavExtractor(env.observation_space, 64, *variant).parameters())
        for variant in VARIANTS
    }
    assert len(set(sizes.values())) == len(VARIANTS)


@pytest.mark.parametrize("kwargs", [dict(obstacle_memory="map"), dict(target_aggregation="attention")])
def test_unknown_variant_raises(env, kwargs):
    with pytest.raises(ValueError, match="Unknown"):
        IOMNavExtractor(env.observation_space, **kwargs)


def test_image_of_any_shape_is_flattened(env):
    space = gym.spaces.Dict({**env.observation_space.spaces, "image": gym.spaces.Box(0, 1, (8, 3, 3), np.float32)})
    observations = {key: th.as_tensor(np.stack([value.sample()] * 2)) for key, value in space.items()}
    assert IOMNavExtractor(space, 16)(observations).shape == (2, 16)


def test_iom_empty_rows_contribute_nothing(batch):
    th.manual_seed(0)
    iom, mask, pose = batch["iom"], batch["iom_mask"], batch["pose"]
    encoder, wider = IOMEncoder(iom.shape[1]), IOMEncoder(iom.shape[1] + 3)
    wider.load_state_dict(
        encoder.state_dict() | {"across_rows.weight": th.cat((encoder.across_rows.weight, th.randn(1, 3)), dim=1)}
    )
    padded = th.cat((iom, th.randn(iom.shape[0], 3, iom.shape[2])), dim=1)  # empty rows hold garbage
    padded_mask = th.cat((mask, th.zeros(mask.shape[0], 3)), dim=1)
    expected = encoder(iom, mask, pose)
    th.testing.assert_close(wider(padded, padded_mask, pose), expected)
    assert expected.abs().sum() > 0
    assert (encoder(iom, th.zeros_like(mask), pose) == 0).all()


def test_egocentric_iom_ignores_empty_rows_and_row_order(batch):
    th.manual_seed(0)
    encoder = EgocentricIOMEncoder()
    iom, mask, pose = batch["iom"], batch["iom_mask"], batch["pose"]
    expected = encoder(iom, mask, pose)
    order = th.randperm(iom.shape[1])
    th.testing.assert_close(encoder(iom[:, order], mask[:, order], pose), expected, rtol=1e-5, atol=1e-6)
    garbage = th.where(mask[..., None] > 0, iom, th.randn_like(iom))
    th.testing.assert_close(encoder(garbage, mask, pose), expected)
    assert (encoder(iom, th.zeros_like(mask), pose) == 0).all()
    assert (mask.sum(1) > 1).any()  # some samples pool several rows


def rotated_world(iom: th.Tensor, pose: th.Tensor, steps: int) -> tuple[th.Tensor, th.Tensor]:
    """The same IOM and pose with the world turned ``steps`` x 45 degrees clockwise about the origin
    (only whole multiples of 90 degrees keep the positions on the grid)."""
    angle = steps * th.pi / 4
    sin, cos = np.sin(angle), np.cos(angle)

    def turn(xz: th.Tensor) -> th.Tensor:  # yaw measured from +z towards +x
        return th.stack((xz[..., 0] * cos + xz[..., 1] * sin, -xz[..., 0] * sin + xz[..., 1] * cos), -1)

    turned_iom = th.cat((iom[..., :8].roll(steps, dims=-1), turn(iom[..., 8:])), -1)
    turned_pose = th.cat((turn(pose[:, :2]), (pose[:, 2:3] + angle) % (2 * th.pi), pose[:, 3:]), -1)
    return turned_iom, turned_pose


@pytest.mark.parametrize("steps", [2, 4, 6])
def test_egocentric_iom_is_unchanged_by_turning_world_and_agent_together(batch, steps):
    th.manual_seed(0)
    encoder = EgocentricIOMEncoder()
    iom, mask, pose = batch["iom"], batch["iom_mask"], batch["pose"]
    turned_iom, turned_pose = rotated_world(iom, pose, steps)
    th.testing.assert_close(encoder(turned_iom, mask, turned_pose), encoder(iom, mask, pose), rtol=1e-5, atol=1e-5)
    paper = IOMEncoder(iom.shape[1])  # the paper's world-frame codes change with the world
    assert not th.allclose(paper(turned_iom, mask, turned_pose), paper(iom, mask, pose))


def test_egocentric_iom_tells_blocked_ahead_from_free_ahead():
    """A scripted set: the agent at a cell whose code for its own heading is -1 (blocked) or +1 (free),
    every heading, with other rows around: the current-cell part of M_t separates the two exactly, and a
    rotation of the agent alone changes which code is ahead."""
    iom, mask, pose, blocked = [], [], [], []
    for heading in range(8):
        for ahead in (-1.0, 1.0):
            table = th.zeros(14, 10)
            table[0, heading] = ahead  # the current cell, at the origin
            table[0, (heading + 3) % 8] = -ahead  # another heading with the opposite code
            table[1, 8:] = th.tensor([0.25, 0.0])
            table[1, heading] = -ahead  # a neighbour cell with the opposite code ahead
            iom.append(table)
            mask.append(th.tensor([1.0, 1.0] + [0.0] * 12))
            pose.append(th.tensor([0.0, 0.0, heading * th.pi / 4, 0.0]))
            blocked.append(ahead < 0)
    iom, mask, pose, blocked = th.stack(iom), th.stack(mask), th.stack(pose), th.tensor(blocked)
    features = EgocentricIOMEncoder()(iom, mask, pose)
    ahead_code = features[:, -8]  # the current cell's code 0: the heading the agent faces
    assert (ahead_code[blocked] == -1).all() and (ahead_code[~blocked] == 1).all()
    turned = pose.clone()
    turned[:, 2] += th.pi / 4  # one RotateRight: now code 0 is the next heading, which is unknown
    assert (EgocentricIOMEncoder()(iom, mask, turned)[:, -8] == 0).all()


@pytest.mark.parametrize("encoder_class", [IOMEncoder, EgocentricIOMEncoder, GridMapEncoder])
def test_obstacle_memory_is_translation_invariant(batch, encoder_class):
    th.manual_seed(0)
    iom, mask, pose = batch["iom"], batch["iom_mask"], batch["pose"]
    encoder = {IOMEncoder: lambda: IOMEncoder(iom.shape[1])}.get(encoder_class, encoder_class)()
    offset = th.tensor([1.25, -0.75])
    moved_iom = iom.clone()
    moved_iom[..., 8:] += offset * mask.unsqueeze(-1)
    moved_pose = pose.clone()
    moved_pose[:, :2] += offset
    th.testing.assert_close(encoder(moved_iom, mask, moved_pose), encoder(iom, mask, pose))


def test_grid_map_marks_blocked_neighbour_cells():
    iom = th.zeros(1, 2, 10)
    iom[0, 0, 0] = -1.0  # heading 0 (+z) blocked at the start
    iom[0, 1, 2], iom[0, 1, 8] = 1.0, 0.25  # heading 2 (+x) passable at (0.25, 0)
    grid = GridMapEncoder(size=8).rasterise(iom, th.ones(1, 2), th.tensor([[0.25, 0.0, 0.0, 0.0]]))
    free, blocked = th.nonzero(grid[0, 0]).tolist(), th.nonzero(grid[0, 1]).tolist()
    assert sorted(free) == [[4, 3], [4, 4], [4, 5]]  # (row z, column x): start, agent, east of the agent
    assert blocked == [[5, 3]]


def test_relative_iom_offsets_only_the_positions(batch):
    iom, pose = batch["iom"], batch["pose"]
    expected = th.cat((iom[..., :8], iom[..., 8:] - pose[:, None, :2]), dim=-1)
    assert th.equal(relative_iom(iom, pose), expected)


def test_target_embedding_equals_embedding_only_the_filled_rows(batch):
    """Every row embedded, then masked: the same as embedding the filled rows and zeros elsewhere."""
    th.manual_seed(0)
    embedding = TargetEmbedding()
    memory, mask, pose = batch["target_memory"], batch["target_mask"], batch["pose"]
    filled = mask > 0
    rows = relative_memory(memory[filled], pose.unsqueeze(1).expand(-1, memory.shape[1], -1)[filled])
    embedded = th.relu(embedding.out(th.relu(embedding.hidden(rows))))
    expected = th.zeros(*memory.shape[:2], 32).index_put((filled,), embedded)
    th.testing.assert_close(embedding(memory, pose, mask), expected)
    assert filled.any() and (~filled).any()


@pytest.mark.parametrize("aggregator_class", [NTMA, MeanMemory])
def test_target_memory_ignores_empty_rows(batch, aggregator_class):
    th.manual_seed(0)
    aggregator = (NTMA(22) if aggregator_class is NTMA else aggregator_class()).eval()
    memory, mask, pose, goal = batch["target_memory"], batch["target_mask"], batch["pose"], batch["goal"]
    expected = aggregator(memory, mask, pose, goal)
    noise = th.randn(memory.shape[0], 5, memory.shape[2])  # empty rows hold garbage: the mask decides
    longer = aggregator(th.cat((memory, noise), dim=1), th.cat((mask, th.zeros(mask.shape[0], 5)), dim=1), pose, goal)
    th.testing.assert_close(longer, expected)
    empty = mask.sum(dim=1) == 0
    assert empty.any() and (~empty).any()
    assert (expected[empty] == 0).all() and (expected[~empty].abs().sum(dim=1) > 0).all()


def test_ntma_attention_is_a_distribution_over_filled_rows(env, batch):
    th.manual_seed(0)
    extractor = IOMNavExtractor(env.observation_space).eval()
    extractor(batch)
    attention, mask = extractor.attention, batch["target_mask"]
    assert attention.shape == mask.shape
    assert (attention[mask == 0] == 0).all()
    filled = mask.sum(dim=1) > 0
    th.testing.assert_close(attention[filled].sum(dim=1), th.ones(int(filled.sum())))


def test_ntma_matches_formula_9_computed_head_by_head(batch):
    th.manual_seed(0)
    ntma = NTMA(22).eval()
    with th.no_grad():
        ntma.head_mix.copy_(th.tensor([0.7, -0.2, 0.4, 0.1]))
    memory, mask, pose, goal = batch["target_memory"], batch["target_mask"], batch["pose"], batch["goal"]
    t_hat = ntma.memory(memory, pose, mask)
    p_hat = ntma.query_net(th.cat((ntma.semantic(goal), pose), dim=-1))
    d_k = 32 // 4
    w_q, w_k = ntma.query.weight.T, ntma.key.weight.T  # x @ W, as in the paper
    heads = []
    for i in range(4):
        q_i = p_hat @ w_q[:, i * d_k : (i + 1) * d_k]  # (B, d_k)
        k_i = t_hat @ w_k[:, i * d_k : (i + 1) * d_k]  # (B, tau, d_k)
        scores = th.einsum("bd,bnd->bn", q_i, k_i) / d_k**0.5
        heads.append(th.softmax(scores.masked_fill(mask == 0, -1e30), dim=-1) * mask)
    weights = th.einsum("h,hbn->bn", ntma.head_mix, th.stack(heads))  # cat(h_i) W^O
    expected = th.einsum("bn,bnd->bd", weights, t_hat @ ntma.value.weight.T)  # ... V
    th.testing.assert_close(ntma(memory, mask, pose, goal), expected)
    th.testing.assert_close(ntma.last_attention, weights)


def test_ntma_empty_memory_gives_zeros_without_autograd():
    ntma = NTMA(22).eval()
    with th.inference_mode():
        out = ntma(th.randn(4, 27, 9), th.zeros(4, 27), th.randn(4, 4), th.eye(22)[:4])
    assert out.shape == (4, ntma.out_dim) and (out == 0).all() and (ntma.last_attention == 0).all()


def test_ntma_empty_memory_has_finite_gradients():
    ntma = NTMA(22).train()
    goal = th.eye(22)[:4]
    out = ntma(th.randn(4, 27, 9), th.zeros(4, 27), th.randn(4, 4, requires_grad=True), goal)
    out.sum().backward()
    assert (out == 0).all()
    assert all(th.isfinite(p.grad).all() for p in ntma.parameters() if p.grad is not None)


# --------------------------------------------------------------------------- single-call LSTM pass
def stock_and_ours(lstm: nn.LSTM, features: th.Tensor, states: tuple, starts: th.Tensor) -> list[list[th.Tensor]]:
    """Outputs, final states and gradients (features, initial states, weights) of both passes."""
    results = []
    for process in (RecurrentActorCriticPolicy._process_sequence, IOMLstmPolicy._process_sequence):
        inputs = [features.clone().requires_grad_(), *(s.clone().requires_grad_() for s in states)]
        lstm.zero_grad()
        output, (hidden, cell) = process(inputs[0], (inputs[1], inputs[2]), starts, lstm)
        (output.sin().sum() + hidden.cos().sum() + (cell * cell).sum()).backward()
        results.append([output, hidden, cell, *(x.grad for x in inputs), *(p.grad.clone() for p in lstm.parameters())])
    return results


@pytest.mark.parametrize("num_layers", [1, 2])
@pytest.mark.parametrize(
    ("length", "starts"),
    [
        (6, {(0, 0), (2, 0), (3, 0)}),  # starts at the first step only: one LSTM call
        (6, set()),
        (6, {(0, 0), (1, 3), (3, 5)}),  # a start mid-sequence: stock per-step fallback
        (1, {(1, 0), (2, 0)}),  # rollout collection: lstm_cell
    ],
)
def test_fast_sequence_pass_matches_stock(num_layers, length, starts):
    th.manual_seed(0)
    n_seq, lstm = 4, nn.LSTM(5, 7, num_layers=num_layers)
    episode_starts = th.zeros(n_seq, length)
    for seq, step in starts:
        episode_starts[seq, step] = 1.0
    states = (th.randn(num_layers, n_seq, 7), th.randn(num_layers, n_seq, 7))
    stock, ours = stock_and_ours(lstm, th.randn(n_seq * length, 5), states, episode_starts.flatten())
    for expected, actual in zip(stock, ours, strict=True):
        th.testing.assert_close(actual, expected, rtol=1e-6, atol=1e-6)


def test_first_step_starts_run_one_lstm_call():
    lstm, calls = nn.LSTM(5, 7), []
    lstm.register_forward_hook(lambda *_: calls.append(1))
    starts = th.zeros(3, 8)
    starts[:, 0] = 1.0
    IOMLstmPolicy._process_sequence(th.randn(24, 5), (th.zeros(1, 3, 7), th.zeros(1, 3, 7)), starts.flatten(), lstm)
    assert len(calls) == 1


# --------------------------------------------------------------------------- SB3 integration
def minibatches(buffer: PaddedDictRolloutBuffer, batch_size: int, bucketed: bool) -> list:
    """The buffer's minibatches for one seed, with padded observations or sequence batches."""
    buffer.sequence_batches = bucketed
    np.random.seed(0)
    return list(buffer.get(batch_size))


@pytest.mark.parametrize("policy_kwargs", [{}, dict(enable_critic_lstm=True, n_lstm_layers=2)])
def test_training_batches_match_the_stock_policy(policy_kwargs, monkeypatch):
    """evaluate_actions on RecurrentPPO's padded batches (real rows only, LSTM by length buckets), given
    padded or bucketed observations: the values, log-probs, entropies and gradients of the stock pass
    (extractor on every row, per-step LSTM) on the padded batch."""
    monkeypatch.setattr(sequences, "CALL_COST_IN_ROWS", 1)  # many buckets, to exercise their bookkeeping
    model = RecurrentPPO(
        IOMLstmPolicy,
        make_vec_env(make_env, n_envs=2, seed=0),
        n_steps=64,
        batch_size=48,
        policy_kwargs=policy_kwargs,
        seed=0,
        device="cpu",
    )
    model.learn(128, callback=FastSequenceBuffer())
    assert model.rollout_buffer.sequence_batches
    policy = model.policy
    policy.features_extractor.target_memory.dropout.p = 0.0
    policy.set_training_mode(True)
    padded_rows = buckets = 0
    for data, bucketed in zip(*(minibatches(model.rollout_buffer, 48, bucketed) for bucketed in (False, True))):
        assert isinstance(bucketed.observations, SequenceBatch)
        mask, actions = data.mask > 0, data.actions.long().flatten()
        padded_rows += int((~mask).sum())
        buckets += len(bucketed.observations.buckets.buckets)
        results = []
        for evaluate, observations in (
            (IOMLstmPolicy.evaluate_actions, bucketed.observations),
            (IOMLstmPolicy.evaluate_actions, data.observations),
            (RecurrentMultiInputActorCriticPolicy.evaluate_actions, data.observations),
        ):
            policy.zero_grad()
            values, log_prob, entropy = evaluate(policy, observations, actions, data.lstm_states, data.episode_starts)
            (values.flatten()[mask].sum() + log_prob[mask].sum() + entropy[mask].sum()).backward()
            results.append(
                [values.flatten()[mask], log_prob[mask], entropy[mask], *(p.grad.clone() for p in policy.parameters())]
            )
        for actual_bucketed, actual, expected in zip(*results, strict=True):
            th.testing.assert_close(actual_bucketed, expected, rtol=1e-5, atol=1e-6)
            th.testing.assert_close(actual, expected, rtol=1e-5, atol=1e-6)
    assert padded_rows > 0 and buckets > len(list(model.rollout_buffer.get(48)))  # some batch ran several buckets


def test_bucketed_observations_are_the_real_rows_in_bucket_order():
    model = RecurrentPPO(
        IOMLstmPolicy, make_vec_env(make_env, n_envs=2, seed=0), n_steps=40, batch_size=32, seed=0, device="cpu"
    )
    model.learn(80, callback=FastSequenceBuffer())
    for padded, bucketed in zip(*(minibatches(model.rollout_buffer, 32, bucketed) for bucketed in (False, True))):
        rows = bucketed.observations.buckets.rows
        assert sorted(rows.tolist()) == padded.mask.nonzero().flatten().tolist()
        for key, value in padded.observations.items():
            assert th.equal(bucketed.observations.observations[key], value[rows])


ROLLOUT_POLICIES = [
    {},
    dict(enable_critic_lstm=True, n_lstm_layers=2),
    dict(shared_lstm=True, enable_critic_lstm=False),
]


def stock_twin(policy: IOMLstmPolicy, **policy_kwargs) -> RecurrentMultiInputActorCriticPolicy:
    """sb3-contrib's own policy with ``policy``'s architecture and weights (its stock passes throughout)."""
    twin = RecurrentMultiInputActorCriticPolicy(
        policy.observation_space,
        policy.action_space,
        lambda _: 1e-4,
        net_arch=dict(pi=[], vf=[64]),
        features_extractor_class=IOMNavExtractor,
        lstm_hidden_size=64,
        **{"enable_critic_lstm": False, **policy_kwargs},
    )
    twin.load_state_dict(policy.state_dict())
    return twin.eval()


@pytest.mark.parametrize("policy_kwargs", ROLLOUT_POLICIES)
def test_rollout_forward_matches_the_stock_policy(policy_kwargs):
    """forward and predict_values (rollout collection): the stock policy's actions, values, log-probs and
    LSTM states."""
    model = RecurrentPPO(
        IOMLstmPolicy,
        make_vec_env(make_env, n_envs=3, seed=0),
        n_steps=16,
        batch_size=48,
        policy_kwargs=policy_kwargs,
        seed=0,
        device="cpu",
    )
    policy, env = model.policy.eval(), model.env
    stock = stock_twin(policy, **policy_kwargs)
    obs, states = env.reset(), None
    starts = th.ones(3)
    for step in range(12):
        tensors = {key: th.as_tensor(value) for key, value in obs.items()}
        states = states or RNNStates(*(2 * [tuple(th.zeros(policy.lstm_actor.num_layers, 3, 64) for _ in range(2))]))
        outputs = []
        for each in (policy, stock):
            th.manual_seed(step)
            with th.no_grad():
                outputs.append(each(tensors, states, starts, deterministic=step % 2 == 0))
        (actions, values, log_prob, new_states), (stock_actions, stock_values, stock_log_prob, stock_states) = outputs
        assert th.equal(actions, stock_actions)
        th.testing.assert_close(values, stock_values)
        th.testing.assert_close(log_prob, stock_log_prob)
        for ours, expected in zip((*new_states.pi, *new_states.vf), (*stock_states.pi, *stock_states.vf), strict=True):
            th.testing.assert_close(ours, expected)
        with th.no_grad():
            values_only = [each.predict_values(tensors, states.vf, starts) for each in (policy, stock)]
        th.testing.assert_close(*values_only)
        th.testing.assert_close(values_only[0], values)
        obs, _, dones, _ = env.step(actions.numpy())
        states, starts = new_states, th.as_tensor(dones, dtype=th.float32)


def test_grid_map_policy_learns_and_predicts():
    model = RecurrentPPO(
        IOMLstmPolicy,
        make_env(),
        n_steps=32,
        batch_size=32,
        seed=0,
        device="cpu",
        policy_kwargs=dict(features_extractor_kwargs=dict(obstacle_memory="grid_map")),
    )
    model.learn(32)
    action, state = model.predict(make_env().reset(seed=0)[0], deterministic=True)
    assert model.action_space.contains(int(action)) and state[0].shape == (1, 1, 64)


@pytest.mark.parametrize(
    ("lengths", "starts_mid_sequence"),
    [([5, 1, 3, 1, 1, 2], False), ([40, 2, 2, 1, 1, 1, 1, 1, 1], False), ([3, 3], True)],
)
def test_length_buckets_run_the_padded_lstm_on_real_rows_only(lengths, starts_mid_sequence):
    th.manual_seed(0)
    n_seq, longest, lstm = len(lengths), max(lengths), nn.LSTM(5, 7)
    real = th.arange(longest) < th.tensor(lengths)[:, None]  # (n_seq, longest)
    episode_starts = th.zeros(n_seq, longest)
    episode_starts[::2, 0] = 1.0
    if starts_mid_sequence:
        episode_starts[0, 1] = 1.0
    buckets = LengthBuckets.of(real.flatten(), episode_starts.flatten(), n_seq)
    if starts_mid_sequence:
        assert buckets is None
        return
    assert sorted(buckets.rows.tolist()) == real.flatten().nonzero().flatten().tolist()
    features = th.randn(n_seq * longest, 5)
    states = (th.randn(1, n_seq, 7), th.randn(1, n_seq, 7))
    expected, _ = RecurrentActorCriticPolicy._process_sequence(features, states, episode_starts.flatten(), lstm)
    output = buckets.run_lstm(features[buckets.rows], states, episode_starts.flatten(), lstm)
    th.testing.assert_close(output, expected[buckets.rows], rtol=1e-6, atol=1e-6)
    scattered = buckets.scatter(output)
    th.testing.assert_close(scattered[real.flatten()], expected[real.flatten()], rtol=1e-6, atol=1e-6)
    assert (scattered[~real.flatten()] == 0).all()
    assert len(buckets.buckets) == (1 if longest < 10 else 2)  # the 40-step sequence runs alone
    for bucket in buckets.buckets:  # shapes on the grid
        assert bucket.length == sequences.grid_size(bucket.length)
        assert len(bucket.sequences) == sequences.grid_size(len(bucket.sequences))


def test_grid_size_rounds_up_by_at_most_a_quarter():
    sizes = [sequences.grid_size(n) for n in range(1, 257)]
    assert sizes[:8] == list(range(1, 9))
    assert all(n <= size <= 1.25 * n for n, size in enumerate(sizes, start=1))
    assert len(set(sizes)) == 8 + 4 * 5  # exact to 8, then 4 sizes per octave up to 256


def test_length_buckets_refuse_gaps():
    real = th.tensor([[True, False, True], [True, True, False]])
    assert LengthBuckets.of(real.flatten(), th.zeros(6), 2) is None


def test_categorical_helpers_match_sb3_distribution():
    th.manual_seed(0)
    logits = th.randn(64, 7) * 3
    distribution = CategoricalDistribution(7).proba_distribution(logits)
    actions = distribution.sample()
    log_prob, entropy = categorical_log_prob_entropy(logits, actions)
    th.testing.assert_close(log_prob, distribution.log_prob(actions))
    th.testing.assert_close(entropy, distribution.entropy())
    for deterministic in (True, False):
        th.manual_seed(1)
        expected = distribution.get_actions(deterministic=deterministic)
        th.manual_seed(1)
        drawn, drawn_log_prob = categorical_actions(logits, deterministic)
        assert th.equal(drawn, expected)
        th.testing.assert_close(drawn_log_prob, distribution.log_prob(expected))
    assert (drawn != drawn[0]).any()  # the draws vary


@pytest.mark.parametrize("shape", [(6, 4, 3), (6, 4, 27), (9, 5), (2, 1)])
@pytest.mark.parametrize("axis", [-1, 1])
def test_torch_softmax_of_any_axis_length_matches_torch(shape, axis):
    """Short axes take another memory layout (faster on CPU): same values and gradients."""
    th.manual_seed(0)
    inputs = th.randn(*shape, requires_grad=True)
    weights = th.randn(shape)
    ours_grad, reference_grad = (
        th.autograd.grad((f(inputs) * weights).sum(), inputs)[0]
        for f in (lambda x: softmax(x, axis), lambda x: th.softmax(x, dim=axis))
    )
    th.testing.assert_close(softmax(inputs, axis), th.softmax(inputs, dim=axis), rtol=0, atol=1e-7)
    th.testing.assert_close(ours_grad, reference_grad, rtol=0, atol=1e-6)
    ours_grad, reference_grad = (
        th.autograd.grad((f(inputs) * weights).sum(), inputs)[0]
        for f in (log_softmax, lambda x: th.log_softmax(x, dim=-1))
    )
    th.testing.assert_close(log_softmax(inputs), th.log_softmax(inputs, dim=-1), rtol=0, atol=1e-6)
    th.testing.assert_close(ours_grad, reference_grad, rtol=0, atol=1e-6)


@pytest.mark.parametrize("deterministic", [True, False])
def test_categorical_draws_refuse_non_finite_logits(deterministic):
    with pytest.raises(ValueError, match="NaN or infinite"):
        categorical_actions(th.tensor([[0.0, float("nan")], [0.0, 1.0]]), deterministic)


def test_ntma_trimming_empty_rows_changes_nothing(batch, monkeypatch):
    """A large batch computes only its samples with a filled row, up to the last row filled in any: the
    same features, attention and gradients as the whole batch (in float64: the float32 sums of the two
    differ by rounding)."""
    th.manual_seed(0)
    ntma = NTMA(22, dropout=0.0).double().train()
    inputs = [
        batch[key].repeat(40, *([1] * (batch[key].dim() - 1))).double()
        for key in ("target_memory", "target_mask", "pose", "goal")
    ]
    assert inputs[1].shape[0] * inputs[1].shape[1] > ntma_module.TRIM_ABOVE
    assert not inputs[1][:, -1].any() and 0 < inputs[1].any(1).sum() < len(inputs[1])  # both trimmings apply
    results = []
    for trim_above in (ntma_module.TRIM_ABOVE, 10**9):
        monkeypatch.setattr(ntma_module, "TRIM_ABOVE", trim_above)
        ntma.zero_grad()
        features = ntma(*inputs)
        (features * th.linspace(-1, 1, features.numel(), dtype=th.float64).reshape(features.shape)).sum().backward()
        results.append([features, ntma.last_attention, *(p.grad.clone() for p in ntma.parameters())])
    for trimmed, whole in zip(*results, strict=True):
        th.testing.assert_close(trimmed, whole, rtol=1e-9, atol=1e-12)


def test_ntma_trimming_an_empty_batch_keeps_zero_gradients(monkeypatch):
    monkeypatch.setattr(ntma_module, "TRIM_ABOVE", 0)
    ntma = NTMA(22).train()
    ntma(th.randn(8, 27, 9), th.zeros(8, 27), th.randn(8, 4), th.eye(22)[:8]).sum().backward()
    assert all(p.grad is not None and (p.grad == 0).all() for p in ntma.parameters())  # as without trimming


def test_ntma_dropout_acts_in_training_only(batch):
    """Training-mode outputs vary from call to call (dropout on the attention maps); eval-mode ones do not."""
    th.manual_seed(0)
    ntma = NTMA(22, dropout=0.5)
    inputs = [batch[key] for key in ("target_memory", "target_mask", "pose", "goal")]
    assert not th.equal(ntma.train()(*inputs), ntma(*inputs))
    assert th.equal(ntma.eval()(*inputs), ntma(*inputs))


@pytest.mark.parametrize(
    ("algo", "policy", "policy_kwargs"),
    [
        (RecurrentPPO, IOMLstmPolicy, {}),
        (
            RecurrentPPO,
            IOMLstmPolicy,
            dict(
                enable_critic_lstm=True,
                features_extractor_kwargs=dict(obstacle_memory="grid_map", target_aggregation="tamsa"),
            ),
        ),
        (PPO, IOMMultiInputPolicy, {}),
        (PPO, "MultiInputPolicy", dict(features_extractor_class=IOMNavExtractor)),
        (A2C, IOMMultiInputPolicy, dict(features_extractor_kwargs=dict(target_aggregation="mean"))),
    ],
)
def test_learns_with_sb3_algorithms(algo, policy, policy_kwargs):
    n_steps = dict(n_steps=64, batch_size=32) if algo is not A2C else dict(n_steps=16)
    model = algo(policy, make_env(), policy_kwargs=policy_kwargs, seed=0, device="cpu", **n_steps)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(192)
    after = list(model.policy.parameters())
    assert isinstance(model.policy.features_extractor, IOMNavExtractor)
    assert all(th.isfinite(p).all() for p in after)
    assert any(not th.equal(a, b) for a, b in zip(after, before, strict=True))


def rollout_actions(model, env: gym.Env, steps: int = 40) -> list[int]:
    obs, _ = env.reset(seed=3)
    state, start, actions = None, np.ones(1, dtype=bool), []
    for _ in range(steps):
        action, state = model.predict(obs, state=state, episode_start=start, deterministic=True)
        obs, _, terminated, truncated, _ = env.step(int(action))
        start = np.array([terminated or truncated])
        if start[0]:
            obs, _ = env.reset()
        actions.append(int(action))
    return actions


def test_save_load_round_trip(tmp_path, env):
    model = RecurrentPPO(IOMLstmPolicy, make_env(), n_steps=32, batch_size=32, seed=0, device="cpu")
    model.learn(32)
    model.save(tmp_path / "model.zip")
    loaded = RecurrentPPO.load(tmp_path / "model.zip", device="cpu")
    assert type(loaded.policy) is IOMLstmPolicy
    for expected, actual in zip(model.policy.state_dict().values(), loaded.policy.state_dict().values(), strict=True):
        assert th.equal(expected, actual)
    assert rollout_actions(loaded, env) == rollout_actions(model, env)


def test_inference_matches_training_pass(env):
    """predict() step by step (lstm_cell) equals one evaluate pass over the whole episode."""
    model = RecurrentPPO(IOMLstmPolicy, make_env(), n_steps=32, batch_size=32, seed=0, device="cpu")
    policy = model.policy.eval()
    obs, _ = env.reset(seed=1)
    frames, state, logits = [], None, []
    for step in range(12):
        frames.append(obs)
        tensor, _ = policy.obs_to_tensor(obs)
        with th.no_grad():
            distribution, state = policy.get_distribution(
                tensor, state or policy_zero_state(policy), th.tensor([float(step == 0)])
            )
        logits.append(distribution.distribution.logits)
        obs, *_ = env.step(step % 5)
    stacked = {key: th.as_tensor(np.stack([f[key] for f in frames])) for key in obs}
    starts = th.zeros(12)
    starts[0] = 1.0
    with th.no_grad():
        distribution, _ = policy.get_distribution(stacked, policy_zero_state(policy), starts)
    th.testing.assert_close(distribution.distribution.logits, th.cat(logits), rtol=1e-5, atol=1e-6)


def policy_zero_state(policy: IOMLstmPolicy) -> tuple[th.Tensor, th.Tensor]:
    return th.zeros(policy.lstm_hidden_state_shape), th.zeros(policy.lstm_hidden_state_shape)


def test_padded_buffer_gives_the_stock_minibatches():
    model = RecurrentPPO(
        IOMLstmPolicy, make_vec_env(make_env, n_envs=3, seed=0), n_steps=40, batch_size=32, seed=0, device="cpu"
    )
    model.learn(120, callback=FastSequenceBuffer())
    buffer = model.rollout_buffer
    assert type(buffer) is PaddedDictRolloutBuffer
    buffer.sequence_batches = False  # the padded observations of the stock buffer
    batches = []
    for buffer_class in (RecurrentDictRolloutBuffer, PaddedDictRolloutBuffer):
        buffer.__class__ = buffer_class
        np.random.seed(0)
        batches.append(list(buffer.get(32)))
    assert len(batches[0]) == 4
    for stock, ours in zip(*batches, strict=True):
        assert stock.observations.keys() == ours.observations.keys()
        for key in stock.observations:
            assert th.equal(stock.observations[key], ours.observations[key])
        for field in ("actions", "old_values", "old_log_prob", "advantages", "returns", "episode_starts", "mask"):
            assert th.equal(getattr(stock, field), getattr(ours, field)), field
        for stock_states, our_states in zip(stock.lstm_states, ours.lstm_states, strict=True):
            assert all(th.equal(a, b) for a, b in zip(stock_states, our_states, strict=True))


@pytest.mark.parametrize(
    ("algo", "policy", "sb3_class"),
    [
        (RecurrentPPO, IOMLstmPolicy, RecurrentMultiInputActorCriticPolicy),
        (PPO, IOMMultiInputPolicy, MultiInputActorCriticPolicy),
    ],
)
def test_fast_predict_matches_sb3(env, algo, policy, sb3_class):
    """FastPredictMixin (and IOMLstmPolicy's distribution-free step): the observation tensors, actions and
    states of SB3's own obs_to_tensor and predict."""
    model = algo(policy, make_env(), n_steps=32, batch_size=32, seed=0, device="cpu")
    if policy is IOMLstmPolicy:
        stock = stock_twin(model.policy)
    else:
        stock = MultiInputActorCriticPolicy(
            model.observation_space,
            model.action_space,
            lambda _: 1e-4,
            net_arch=dict(pi=[64], vf=[64]),
            features_extractor_class=IOMNavExtractor,
        )
        stock.load_state_dict(model.policy.state_dict())
    obs, _ = env.reset(seed=2)
    vectorized = {key: np.stack([value, value * 0.5]) for key, value in obs.items()}
    for observation in (obs, vectorized):
        tensors, is_vectorized = model.policy.obs_to_tensor(observation)
        expected, expected_vectorized = sb3_class.obs_to_tensor(model.policy, observation)
        assert is_vectorized == expected_vectorized
        assert tensors.keys() == expected.keys() and all(th.equal(tensors[k], expected[k]) for k in expected)
        n_envs = tensors["goal"].shape[0]
        for deterministic in (True, False):
            results = []
            for predict in (model.policy.predict, stock.predict):
                th.manual_seed(0)
                _, state = predict(observation, None, np.ones(n_envs, dtype=bool), deterministic)
                results.append(predict(observation, state, np.zeros(n_envs, dtype=bool), deterministic))  # carried
            (actions, states), (expected_actions, expected_states) = results
            assert np.array_equal(actions, expected_actions)
            assert (states is None) == (expected_states is None)
            if states is not None:  # lstm_cell against the LSTM call: equal up to float rounding
                for ours, expected_state in zip(states, expected_states, strict=True):
                    np.testing.assert_allclose(ours, expected_state, rtol=1e-5, atol=1e-6)


def test_shared_lstm_critic_sends_no_gradient_into_the_actor_lstm():
    """With shared_lstm the critic reads the actor's LSTM output detached (as the parent does): the value
    alone gives the LSTM no gradient, on a SequenceBatch and on a padded batch."""
    model = RecurrentPPO(
        IOMLstmPolicy,
        make_vec_env(make_env, n_envs=2, seed=0),
        n_steps=32,
        batch_size=32,
        policy_kwargs=dict(shared_lstm=True, enable_critic_lstm=False),
        seed=0,
        device="cpu",
    )
    model.learn(64, callback=FastSequenceBuffer())
    policy = model.policy
    for sequence_batches in (True, False):
        (data, *_) = minibatches(model.rollout_buffer, 32, sequence_batches)
        policy.zero_grad()
        values, log_prob, _ = policy.evaluate_actions(
            data.observations, data.actions.long().flatten(), data.lstm_states, data.episode_starts
        )
        values.sum().backward()
        assert all(p.grad is None or (p.grad == 0).all() for p in policy.lstm_actor.parameters())
        assert policy.value_net.weight.grad.abs().sum() > 0
        policy.zero_grad()
        log_prob.sum().backward()  # while the action head's loss does reach it
        assert any(p.grad.abs().sum() > 0 for p in policy.lstm_actor.parameters())


def test_same_seed_same_training():
    """Two runs with one seed (RecurrentPPO with our buffer and policy) end with identical weights and
    rollouts; another seed does not (as SB3's test_deterministic)."""

    def trained(seed: int) -> RecurrentPPO:
        model = RecurrentPPO(
            IOMLstmPolicy,
            make_vec_env(make_env, n_envs=2, seed=seed),
            n_steps=32,
            batch_size=32,
            n_epochs=2,
            seed=seed,
            device="cpu",
        )
        return model.learn(128, callback=FastSequenceBuffer())

    first, second, other = trained(0), trained(0), trained(1)
    for a, b in zip(first.policy.state_dict().values(), second.policy.state_dict().values(), strict=True):
        assert th.equal(a, b)
    assert not all(
        th.equal(a, b)
        for a, b in zip(first.policy.state_dict().values(), other.policy.state_dict().values(), strict=True)
    )
    env = make_env()
    assert rollout_actions(first, env) == rollout_actions(second, env)


@pytest.mark.parametrize("key", ["image", "target_memory", "pose"])
def test_non_finite_observations_are_named(env, batch, key):
    extractor = IOMNavExtractor(env.observation_space)
    spoiled = {**batch, key: batch[key].clone()}
    spoiled[key].view(-1)[-1] = float("nan")
    with pytest.raises(ValueError, match=f"Observation key\\(s\\) \\['{key}'\\] hold NaN"):
        extractor(spoiled)
    with th.no_grad():
        extractor.fuse.weight.fill_(float("inf"))
    with pytest.raises(ValueError, match="parameters have diverged"):
        extractor(batch)
