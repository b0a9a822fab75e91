"""Prioritized replay: the sum tree, the buffer's sampling and weights, updates, eviction, snapshots."""
import numpy as np
import pytest

from actors.adder import NStepAdder
from replay.buffer import ReplayBuffer
from replay.priorities import MIN_PRIORITY, SumTree
from tests.test_replay import episode_chunks


def test_sum_tree_draws_slots_in_proportion_to_their_values():
    tree = SumTree(6)  # not a power of two: two padding leaves that must never be drawn
    values = np.array([1.0, 0.0, 3.0, 0.5, 2.5, 1.0])
    tree.set(np.arange(6), values)
    assert tree.total == pytest.approx(values.sum())
    draws = np.concatenate([tree.sample(64, np.random.default_rng(i)) for i in range(500)])
    frequencies = np.bincount(draws, minlength=8) / len(draws)
    np.testing.assert_allclose(frequencies[:6], values / values.sum(), atol=0.01)
    assert frequencies[1] == 0 and frequencies[6:].sum() == 0  # zero values and padding: never
    # set() and rebuild() agree, and updating one slot moves the total by the change
    other = SumTree(6)
    other.rebuild(values)
    np.testing.assert_array_equal(other.tree, tree.tree)
    tree.set(np.array([2]), np.array([0.0]))
    assert tree.total == pytest.approx(values.sum() - 3.0)
    with pytest.raises(ValueError, match="finite and >= 0"):
        tree.set(np.array([0]), np.array([np.nan]))
    with pytest.raises(ValueError, match="every priority is zero"):
        SumTree(4).sample(8, np.random.default_rng(0))


def chunk_with_priorities(actor: str, priorities, episode: int = 0) -> dict:
    """One finished episode of len(priorities) steps in one chunk (transition t has reward t)."""
    chunk = episode_chunks(actor, episode, len(priorities), send_every=len(priorities))[0]
    chunk["priorities"] = np.asarray(priorities, np.float32)
    return chunk


def test_prioritized_buffer_samples_by_priority_to_the_alpha_with_importance_weights():
    alpha, beta = 0.5, 0.4
    buffer = ReplayBuffer(100, prioritized=True, priority_exponent=alpha, importance_exponent=beta)
    priorities = np.array([4.0, 1.0, 0.25, 9.0])
    buffer.insert_chunk(chunk_with_priorities("a", priorities))
    expected = priorities**alpha / (priorities**alpha).sum()
    batches = [buffer.sample(100, np.random.default_rng(i)) for i in range(300)]
    rewards = np.concatenate([b["rewards"] for b in batches]).astype(int)  # transition t has reward t
    np.testing.assert_allclose(np.bincount(rewards, minlength=4) / len(rewards), expected, atol=0.01)
    # w_i = (N P(i))^-β over the batch's largest; the ids name the sampled transitions
    batch = batches[0]
    np.testing.assert_array_equal(batch["ids"], batch["rewards"].astype(int))
    raw = (4 * expected[batch["ids"]]) ** -beta
    np.testing.assert_allclose(batch["weights"], raw / raw.max(), rtol=1e-5)
    assert batch["weights"].max() == pytest.approx(1.0) and batch["weights"].min() > 0
    # uniform replay: the same fields, weight 1
    uniform = ReplayBuffer(100)
    uniform.insert_chunk(chunk_with_priorities("a", priorities))
    assert (uniform.sample(50, np.random.default_rng(0))["weights"] == 1).all()


def test_priority_updates_apply_to_stored_transitions_and_skip_evicted_ones():
    buffer = ReplayBuffer(4, prioritized=True, priority_exponent=1.0)
    buffer.insert_chunk(chunk_with_priorities("a", [3.0, 1.0, 2.0]))
    buffer.insert_chunk(chunk_with_priorities("a", [-1.0], episode=1))  # not known: the largest seen
    np.testing.assert_allclose(buffer._priority[:4], [3.0, 1.0, 2.0, 3.0])
    buffer = ReplayBuffer(4, prioritized=True, priority_exponent=1.0)
    buffer.insert_chunk(chunk_with_priorities("a", [1.0, 2.0, 2.0]))
    applied = buffer.update_priorities(np.array([0, 2]), np.array([0.0, 6.0], np.float32))
    assert applied == 2 and buffer.priority_updates == 2
    np.testing.assert_allclose(buffer._priority[:3], [MIN_PRIORITY, 2.0, 6.0])  # zero error: the floor
    assert buffer.tree.total == pytest.approx(MIN_PRIORITY + 8.0)
    # Three more transitions evict ids 0-2 (capacity 4): updates for them are stale, and no
    # slot that an evicted transition left behind can be drawn.
    buffer.insert_chunk(chunk_with_priorities("a", [1.0, 1.0, 1.0], episode=2))
    assert (buffer.tail, buffer.head) == (2, 6)
    assert buffer.update_priorities(np.array([0, 1, 5]), np.array([5.0, 5.0, 3.0], np.float32)) == 1
    assert buffer.stale_priority_updates == 2
    ids = np.concatenate([buffer.sample(32, np.random.default_rng(i))["ids"] for i in range(20)])
    assert set(ids) == {2, 3, 4, 5}
    with pytest.raises(ValueError, match="finite"):
        buffer.update_priorities(np.array([3]), np.array([-1.0], np.float32))


def test_snapshots_keep_priorities():
    buffer = ReplayBuffer(50, prioritized=True)
    for episode in range(3):
        buffer.insert_chunk(chunk_with_priorities("a", np.arange(1, 9) * (episode + 1.0), episode=episode))
    buffer.update_priorities(np.array([3, 7]), np.array([30.0, 0.5], np.float32))
    again = ReplayBuffer(50, prioritized=True)
    again.restore({name: np.array(value) for name, value in buffer.state().items()})
    np.testing.assert_array_equal(again._priority, buffer._priority)
    assert again.max_priority == buffer.max_priority == 30.0 and again.tree.total == pytest.approx(buffer.tree.total)
    for key, value in buffer.sample(200, np.random.default_rng(1)).items():
        if key != "ids":
            np.testing.assert_array_equal(again.sample(200, np.random.default_rng(1))[key], value)
    # ids handed out before the restart are stale after it, stored or not: new inserts must not
    # take the priority meant for a transition that was lost with the restart
    assert again.update_priorities(np.array([3, buffer.head]), np.array([1.0, 1.0], np.float32)) == 0
    assert again.stale_priority_updates == 2 and len(again) == len(buffer)
    assert again.sample(10, np.random.default_rng(0))["ids"].min() >= again.tail > buffer.head


def test_the_actor_computes_initial_priorities_from_its_own_q_values():
    """|R + γ_n max Q(s_{t+k}) - Q(s_t, a_t)| from the Q-values the policy acted on; -1 where the
    frame t+k has not been acted on yet."""
    adder = NStepAdder(2, 0.5)
    adder.reset(np.zeros((2, 2), np.uint8), np.zeros((2, 2), np.uint8))
    q = [np.array([1.0, 2.0, 0.0]), np.array([0.5, 0.0, 4.0]), np.array([3.0, 1.0, 1.0]), np.array([0.0, 0.0, 8.0])]
    for t in range(4):
        adder.add(1, 1.0, np.full((2, 2), t + 1, np.uint8), t == 3, False, q=q[t])
        if t == 2:
            early = adder.chunk("a")  # transitions 0 and 1 are complete; frame 3 is not acted on yet
    late = adder.chunk("a")
    # transition 0: R = 1 + 0.5 = 1.5, bootstrap 0.25 * max Q(s_2) = 0.75, Q(s_0, 1) = 2
    assert early["priorities"].tolist() == pytest.approx([abs(1.5 + 0.75 - 2.0), -1.0])
    # transition 1 (in the late chunk? no: sent early with -1); 2 and 3 end the episode: no bootstrap
    assert late["obs_index"].tolist() == [2, 3]
    assert late["priorities"].tolist() == pytest.approx([abs(1.5 - 1.0), abs(1.0 - 0.0)])
