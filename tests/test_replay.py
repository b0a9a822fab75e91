import numpy as np
import pytest

from actors.adder import NStepAdder
from common import wire
from replay.buffer import ReplayBuffer
from replay.rate_limiter import SampleToInsertRatio


def episode_chunks(actor, episode, length, n=1, gamma=0.5, send_every=4, value=None, terminated=True):
    """Chunks of one synthetic episode: frame t is filled with t (or value)."""
    adder = NStepAdder(n, gamma)
    adder.episode = episode - 1
    frame = lambda t: np.full((4, 4), t if value is None else value, np.uint8)  # noqa: E731
    adder.reset(frame(0), np.full((4, 4), 200, np.uint8))
    chunks = []
    for t in range(length):
        last = t == length - 1
        adder.add(t % 3, float(t), frame(t + 1), terminated and last, not terminated and last)
        if adder.pending >= send_every or last:
            chunks.append(wire.decode(wire.encode("transitions", contract="t", **adder.chunk(actor))))
    return chunks


def test_nstep_adder_returns_and_discounts():
    adder = NStepAdder(3, 0.5)
    adder.reset(np.zeros((2, 2), np.uint8), np.zeros((2, 2), np.uint8))
    for t in range(5):
        adder.add(1, 1.0, np.full((2, 2), t + 1, np.uint8), t == 4, False)
    c = adder.chunk("a")
    assert c["obs_index"].tolist() == [0, 1, 2, 3, 4]
    assert c["next_index"].tolist() == [3, 4, 5, 5, 5]
    np.testing.assert_allclose(c["rewards"], [1.75, 1.75, 1.75, 1.5, 1.0])
    np.testing.assert_allclose(c["discounts"], [0.125, 0.125, 0.0, 0.0, 0.0])
    # truncation keeps bootstrapping
    adder.reset(np.zeros((2, 2), np.uint8), np.zeros((2, 2), np.uint8))
    for t in range(2):
        adder.add(0, 0.0, np.zeros((2, 2), np.uint8), False, t == 1)
    np.testing.assert_allclose(adder.chunk("a")["discounts"], [0.25, 0.5])


def test_buffer_stores_frames_once_and_samples_what_was_inserted():
    buffer = ReplayBuffer(100)
    for chunk in episode_chunks("a", 0, 10):
        buffer.insert_chunk(chunk)
    assert len(buffer) == 10 and buffer.frames_written == 12  # goal + 11 frames
    batch = buffer.sample(64, np.random.default_rng(0))
    # transition t: obs frame t, next frame t+1, reward t
    np.testing.assert_array_equal(batch["obs"][:, 0, 0] + 1, batch["next_obs"][:, 0, 0])
    np.testing.assert_array_equal(batch["obs"][:, 0, 0], batch["rewards"])
    assert batch["goals"].shape == (1, 4, 4) and set(batch["goal_index"]) == {0}
    assert set(batch["obs"][:, 0, 0]) == set(range(10))  # uniform sampling reaches everything


def test_capacity_evicts_oldest_first_and_goals_by_reference():
    buffer = ReplayBuffer(25)
    for episode in range(5):
        for chunk in episode_chunks("a", episode, 10, value=episode):
            buffer.insert_chunk(chunk)
    assert len(buffer) == 25
    batch = buffer.sample(500, np.random.default_rng(1))
    assert set(batch["obs"][:, 0, 0]) == {2, 3, 4}  # episodes 0 and 1 are gone, 2 half gone
    # goals travel by reference: one image per episode in the batch, an index per transition
    assert len(batch["goals"]) == 3 and batch["goal_index"].max() == 2


def test_frame_ring_evicts_transitions_whose_frames_are_gone():
    buffer = ReplayBuffer(100, frame_capacity=30)
    for episode in range(6):
        for chunk in episode_chunks("a", episode, 8, value=episode):
            buffer.insert_chunk(chunk)
    assert len(buffer) < 48
    batch = buffer.sample(300, np.random.default_rng(2))
    assert min(batch["obs"][:, 0, 0]) >= 3  # nothing from overwritten frames comes back
    assert buffer.nbytes <= 30 * 16 + 100 * 48  # 30 frames of 4x4 and 100 rows of 48 bytes


def test_interleaved_actors_and_bad_chunks():
    buffer = ReplayBuffer(1000)
    a, b = episode_chunks("a", 0, 12, value=1), episode_chunks("b", 0, 12, value=2)
    for x, y in zip(a, b):
        buffer.insert_chunk(x)
        buffer.insert_chunk(y)
    assert len(buffer) == 24
    orphan = episode_chunks("c", 0, 12)[1]
    with pytest.raises(ValueError, match="start was not seen"):
        buffer.insert_chunk(orphan)
    chunks = episode_chunks("d", 0, 12)
    buffer.insert_chunk(chunks[0])
    with pytest.raises(ValueError, match="frame gap"):
        buffer.insert_chunk(chunks[2])
    bad = dict(episode_chunks("e", 0, 3)[0])
    bad["next_index"] = np.array([0, 1, 99], np.int32)
    with pytest.raises(ValueError, match="outside its episode"):
        buffer.insert_chunk(bad)
    wrong = episode_chunks("f", 0, 3)[0]
    wrong = dict(wrong, frames=np.zeros((4, 5, 5), np.uint8), goal=np.zeros((5, 5), np.uint8))
    with pytest.raises(ValueError, match="shape"):
        buffer.insert_chunk(wrong)
    assert len(buffer) == 24 + 4  # only the valid chunk of "d" went in
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(0)


def test_rate_limiter_min_size_and_ratio():
    limiter = SampleToInsertRatio(samples_per_insert=8, min_size=10, error_buffer=64)
    assert limiter.can_sample(32, size=5) == (False, "min_size")
    limiter.record_insert(10)
    assert limiter.can_sample(32, size=10) == (True, "")
    # samples may run ahead of inserts * 8 by at most the error buffer (below min_size * 8)
    taken = 0
    while limiter.can_sample(32, size=10)[0]:
        limiter.record_sample(32)
        taken += 32
    assert limiter.can_sample(32, size=10) == (False, "rate_limited")
    assert taken == 64  # diff 80 -> 48 -> 16; one more batch would go below min_diff = 16
    # inserts are allowed up to max_diff: credit = (max_diff + samples) / 8 - inserts
    assert limiter.insert_credit() == (10 * 8 + 64 + taken) // 8 - 10
    limiter.record_insert(limiter.insert_credit())
    assert limiter.insert_credit() == 0
    assert limiter.can_sample(32, size=100)[0]
    with pytest.raises(ValueError, match="error_buffer"):
        SampleToInsertRatio(8, 10, 4)


def test_rate_limiter_keeps_updates_per_step_whatever_the_speeds():
    """Simulated fast actors vs a slow learner, and the reverse: the ratio holds."""
    for actor_speed, learner_speed in ((50, 1), (1, 50)):
        limiter = SampleToInsertRatio(8, 100, 800)
        size = 0
        for _ in range(2000):
            for _ in range(actor_speed):
                if limiter.insert_credit() > 0:
                    limiter.record_insert(1)
                    size += 1
            for _ in range(learner_speed):
                if limiter.can_sample(32, size)[0]:
                    limiter.record_sample(32)
        ratio = limiter.samples / limiter.inserts
        assert abs(ratio - 8) < 1.5, (actor_speed, learner_speed, ratio)


def test_hindsight_relabelling_future_strategy_uses_every_later_structure():
    """Block 1 is placed at step 2, block 2 at step 5 (HER "future"): steps 0..2 are relabelled
    with both later structures (after step 2 and after step 5), steps 3..5 with the one after
    step 5; each relabelled episode ends, terminal, at the placement that built its goal."""
    from envs import shaping

    goal = np.zeros((4, 4), np.uint8)
    goal[3, 0:2] = 255  # the real target differs from what gets built
    frames = [np.zeros((4, 4), np.uint8) for _ in range(7)]
    for t in (3, 4, 5):
        frames[t][3, 2:4] = 255  # first block placed by step 2
    frames[6][3, 2:4] = 255
    frames[6][2, 2:4] = 255  # second block placed by step 5
    # the environment's compute_reward, sparse: 1 where the achieved structure is the goal
    relabel = lambda achieved, desired, infos: shaping.completed(achieved, desired).astype(np.float32)  # noqa: E731

    def run(her_goals):
        adder = NStepAdder(2, 0.5, relabel=relabel, her_goals=her_goals, rng=np.random.default_rng(1))
        adder.reset(frames[0], goal, achieved_goal=frames[0])
        for t in range(6):  # here the frames show only the structure, so they are the achieved goals too
            adder.add(2, 0.0, frames[t + 1], t == 5, False, achieved_goal=frames[t + 1], info={})
        return adder.chunk("a")

    chunk = run(her_goals=4)
    hindsight = chunk["goal_ref"] >= 0
    assert hindsight.sum() == 9 and len(chunk["hindsight_goals"]) == 2
    np.testing.assert_array_equal(chunk["hindsight_goals"][0], frames[3])
    np.testing.assert_array_equal(chunk["hindsight_goals"][1], frames[6])
    ref, obs, nxt = chunk["goal_ref"][hindsight], chunk["obs_index"][hindsight], chunk["next_index"][hindsight]
    rewards, discounts = chunk["rewards"][hindsight], chunk["discounts"][hindsight]
    assert ref.tolist() == [0, 1, 0, 1, 0, 1, 1, 1, 1]
    assert obs.tolist() == [0, 0, 1, 1, 2, 2, 3, 4, 5] and nxt.tolist() == [2, 2, 3, 3, 3, 4, 5, 6, 6]
    np.testing.assert_allclose(rewards, [0, 0, 0.5, 0, 1, 0, 0, 0.5, 1])
    np.testing.assert_allclose(discounts, [0.25, 0.25, 0, 0.25, 0, 0.25, 0.25, 0, 0])
    assert (chunk["priorities"][hindsight] == -1).all()  # the actor has no Q-values under these goals
    # k = 1: one later structure per step, drawn from those still to come
    one = run(her_goals=1)
    relabelled = one["goal_ref"] >= 0
    assert sorted(one["obs_index"][relabelled].tolist()) == [0, 1, 2, 3, 4, 5]
    assert (one["goal_ref"][relabelled][3:] == 1).all()  # after step 2 only the second structure is left
    # the replay stores the relabelled goals and serves them by reference
    buffer = ReplayBuffer(100)
    buffer.insert_chunk(wire.decode(wire.encode("transitions", contract="t", **chunk)))
    assert len(buffer) == 15
    batch = buffer.sample(400, np.random.default_rng(0))
    assert len(batch["goals"]) == 3  # the real target and the two hindsight goals


@pytest.mark.parametrize("n, length, send_every", [(1, 40, 4), (3, 40, 4), (3, 5, 32), (5, 70, 32)])
def test_the_clock_counts_environment_steps_and_real_chunks_pass_the_frame_bound(n, length, send_every):
    """Every step makes one own-goal transition, so the clock is exact at each episode's end,
    and an actor's chunks never carry more frames than the contract allows."""
    from common.config import TrainConfig
    from common.contract import DataContract

    contract = DataContract.from_config(TrainConfig(task="grid-4", n_step=n, gamma=0.5).resolve())
    buffer = ReplayBuffer(1000)
    for episode in range(3):
        for chunk in episode_chunks("actor-0", episode, length, n=n, send_every=send_every):
            frames = np.zeros((len(chunk["frames"]), 4, 4), np.uint8)
            goal = None if chunk["goal"] is None else np.zeros((4, 4), np.uint8)
            contract.check_transitions(dict(chunk, frames=frames, goal=goal, contract=contract.tag,
                                            rewards=np.zeros_like(chunk["rewards"])))  # synthetic rewards: t
            buffer.insert_chunk(chunk)
        assert buffer.env_steps == (episode + 1) * length


def test_a_chunk_with_frames_no_step_made_is_refused_and_moves_no_clock():
    """An actor's credential once ended a run: chunks of 240,000 frames and one transition each
    advanced replay's clock (which counted frames) past the budget."""
    from common.config import TrainConfig
    from common.contract import DataContract

    contract = DataContract.from_config(TrainConfig(task="grid-4", n_step=1, gamma=0.5).resolve())
    chunk = episode_chunks("actor-0", 0, 3, n=1, send_every=8)[0]
    huge = dict(chunk, frames=np.zeros((10_000, 4, 4), np.uint8), goal=np.zeros((4, 4), np.uint8), contract=contract.tag)
    with pytest.raises(wire.WireError, match="frames for 3 steps") as refused:
        contract.check_transitions(huge)
    assert refused.value.reason == "bad_field"


def test_returns_are_bounded_by_the_reward_mode_and_the_tag_names_it():
    from common.config import TrainConfig
    from common.contract import DataContract

    shaped = DataContract.from_config(TrainConfig(task="stacking-2", reward="overlap", n_step=3, gamma=0.5).resolve())
    low, high = shaped.return_bounds  # steps of -1..2: 3 of them at gamma 0.5 sum to 1.75 at most
    assert low == pytest.approx(-1.75, abs=1e-3) and high == pytest.approx(3.5, abs=1e-3)
    sparse = DataContract.from_config(TrainConfig(task="stacking-2", reward="sparse", n_step=1).resolve())
    assert sparse.return_bounds[0] == pytest.approx(0, abs=1e-3) and sparse.return_bounds[1] == pytest.approx(1, abs=1e-3)
    assert shaped.tag.endswith("-roverlap") and sparse.tag.endswith("-rsparse")  # a continued run of another mode refuses
    with pytest.raises(wire.WireError) as refused:
        sparse._returns(np.array([0.0, 1.5], np.float32))
    assert refused.value.reason == "bad_reward"
