import dataclasses
import os
import time

import numpy as np
import pytest
import torch

from common import checkpoint, wire
from common.config import TrainConfig
from actors.adder import NStepAdder
from common.networks import QNetwork, export_weights, load_weights, pool_frames, q_function
from learner.gdqn import QLearner, batch_arrays, batch_to_tensors, mirror_transitions


def fixed_batch(rng, n=32, size=16):
    obs = rng.integers(0, 2, (n, size, size), dtype=np.uint8) * 255
    return {
        "obs": obs, "next_obs": np.roll(obs, 1, axis=2), "goals": obs[:3], "goal_index": rng.integers(0, 3, n),
        "actions": rng.integers(0, 3, n).astype(np.uint8), "rewards": rng.normal(size=n).astype(np.float32),
        "discounts": np.full(n, 0.9, np.float32), "ids": np.arange(n), "weights": np.ones(n, np.float32),
    }


@pytest.mark.parametrize("double_dqn, kind", [(False, "mlp"), (True, "mlp"), (True, "cnn")])
def test_learner_step_lowers_the_loss_on_a_fixed_batch(double_dqn, kind):
    torch.manual_seed(0)
    size = 40 if kind == "cnn" else 16
    config = TrainConfig(double_dqn=double_dqn, target_update_every=10_000, lr=3e-3)
    net = QNetwork((size, size), 3, goal_conditioned=True, kind=kind, pool=1 if kind == "cnn" else 4)
    learner = QLearner(net, config, torch.device("cpu"))
    batch = fixed_batch(np.random.default_rng(0), size=size)
    first = learner.update(batch)["loss"]
    for _ in range(200):
        last = learner.update(batch)["loss"]
    assert last < 0.5 * first, (first, last)
    assert learner.updates == 201


def test_mirror_flips_the_images_and_swaps_left_and_right_where_asked():
    b = batch_arrays(fixed_batch(np.random.default_rng(5), n=6))
    b["action"] = np.array([0, 1, 2, 0, 1, 2])  # left, right, down
    mask = np.array([True, True, True, False, False, False])
    m = mirror_transitions(b, mask)
    assert m["action"].tolist() == [1, 0, 2, 0, 1, 2]
    for key in ("obs", "next_obs", "goal"):
        assert np.array_equal(m[key][:3], b[key][:3, :, ::-1]) and np.array_equal(m[key][3:], b[key][3:])
    for key in ("reward", "discount", "weight"):
        assert np.array_equal(m[key], b[key])
    # A learner with mirror on trains on about half of each batch mirrored.
    learner = QLearner(QNetwork((16, 16), 3, True, pool=4), TrainConfig(mirror=True).resolve(), torch.device("cpu"))
    batch = fixed_batch(np.random.default_rng(6), n=256)
    batch["actions"][:] = 0  # left: a mirrored row is one whose action became right
    seen = []
    compute = learner.gradients.compute
    learner.gradients.compute = lambda b: seen.append(b["action"].copy()) or compute(b)
    learner.update(batch)
    assert 0.35 < seen[0].mean() < 0.65


@pytest.mark.parametrize("goal_conditioned, double_dqn, distinct_goals", [
    (True, False, 3), (True, True, 3), (True, True, 32), (False, True, 3)])
def test_numpy_gradients_match_autograd(goal_conditioned, double_dqn, distinct_goals):
    """The CPU's hand-written MLP update (learner/mlp_gradients.py) is the torch loss's
    update: the same loss, TD errors and clipped gradients on one batch, and the same weights
    after many Adam steps with importance weights, mirroring and target syncs. With a few
    distinct goals it computes each one's part of the first layer once; with one per
    transition (as hindsight relabelling can make them), per transition."""
    learners = []
    for hand_gradients in (True, False):  # (the config's switch: --hand-gradients false trains through autograd)
        config = TrainConfig(double_dqn=double_dqn, mirror=True, target_update_every=7, lr=3e-3, grad_clip=0.5,
                             prioritized=True, hand_gradients=hand_gradients).resolve()
        torch.manual_seed(0)
        learners.append(QLearner(QNetwork((16, 16), 3, goal_conditioned, hidden=(64, 32), pool=4), config,
                                 torch.device("cpu")))
    assert learners[0].gradients is not None and learners[1].gradients is None
    rng = np.random.default_rng(1)

    def fixed_batch_of_goals(rng, n):
        batch = fixed_batch(rng, n=n)
        batch["goals"] = rng.integers(0, 2, (distinct_goals, 16, 16), dtype=np.uint8) * 255
        batch["goal_index"] = rng.permutation(n) % distinct_goals
        return batch

    batch = fixed_batch_of_goals(rng, 32)
    assert (learners[0].gradients.goals_of(batch_arrays(batch))[1] is None) == (distinct_goals == 32 or not goal_conditioned)
    batch["weights"] = rng.uniform(0.2, 1.0, 32).astype(np.float32)
    torch_loss, _, torch_td = learners[1].loss(batch_to_tensors(batch, torch.device("cpu")))
    torch_loss.backward()
    torch.nn.utils.clip_grad_norm_(learners[1].online.parameters(), config.grad_clip)
    out = learners[0].gradients.compute(batch_arrays(batch))
    assert out["loss"] == pytest.approx(torch_loss.item(), rel=1e-5)
    np.testing.assert_allclose(out["td_abs"], torch_td.numpy(), rtol=1e-5, atol=1e-6)
    for mine, theirs in zip(learners[0].online.parameters(), learners[1].online.parameters()):
        np.testing.assert_allclose(mine.grad.numpy(), theirs.grad.numpy(), rtol=1e-4, atol=1e-7)
    for _ in range(40):
        batch = fixed_batch_of_goals(rng, 32)
        batch["weights"] = rng.uniform(0.2, 1.0, 32).astype(np.float32)
        metrics = [learner.update(batch) for learner in learners]
        assert metrics[0]["loss"] == pytest.approx(metrics[1]["loss"], rel=1e-3, abs=1e-6)
        np.testing.assert_allclose(metrics[0]["td_abs"], metrics[1]["td_abs"], rtol=1e-3, atol=1e-5)
    for mine, theirs in zip(learners[0].online.state_dict().values(), learners[1].online.state_dict().values()):
        np.testing.assert_allclose(mine.numpy(), theirs.numpy(), rtol=1e-3, atol=1e-5)
    for mine, theirs in zip(learners[0].target.state_dict().values(), learners[1].target.state_dict().values()):
        np.testing.assert_allclose(mine.numpy(), theirs.numpy(), rtol=1e-3, atol=1e-5)


def test_target_network_syncs_every_k_updates():
    config = TrainConfig(target_update_every=5)
    learner = QLearner(QNetwork((16, 16), 3, True, pool=4), config, torch.device("cpu"))
    batch = fixed_batch(np.random.default_rng(1))
    for i in range(1, 6):
        learner.update(batch)
        same = all(torch.equal(a, b) for a, b in zip(learner.online.parameters(), learner.target.parameters()))
        assert same == (i == 5)


def test_dqn_ignores_the_goal_and_gdqn_uses_it():
    obs = torch.zeros(2, 16, 16, dtype=torch.uint8)
    goals = torch.stack([torch.zeros(16, 16, dtype=torch.uint8), torch.full((16, 16), 255, dtype=torch.uint8)])
    torch.manual_seed(0)
    gdqn = QNetwork((16, 16), 3, True, pool=4)
    q = gdqn(obs, goals)
    assert not torch.allclose(q[0], q[1])
    dqn = QNetwork((16, 16), 3, False, pool=4)
    q = dqn(obs, goals)
    assert torch.allclose(q[0], q[1])


def test_checkpoint_round_trip_is_weights_only(tmp_path):
    config = TrainConfig().resolve()
    learner = QLearner(QNetwork((16, 16), 3, True, pool=4), config, torch.device("cpu"))
    learner.update(fixed_batch(np.random.default_rng(2)))
    state = learner.state()
    state.update(version=4, arch=learner.online.arch, config=config.to_json())
    path = checkpoint.save_checkpoint(str(tmp_path), learner.updates, state)
    loaded = checkpoint.load(path)  # weights_only=True inside
    other = QLearner(QNetwork((16, 16), 3, True, pool=4), config, torch.device("cpu"))
    other.load_state(loaded)
    assert other.updates == 1 and loaded["version"] == 4
    for a, b in zip(other.online.parameters(), learner.online.parameters()):
        assert torch.equal(a, b)
    for i in range(5):
        checkpoint.save_checkpoint(str(tmp_path), 10 + i, state, keep=3)
    assert [p[-7:] for p in checkpoint.list_checkpoints(str(tmp_path))] == ["0012.pt", "0013.pt", "0014.pt"]
    assert not list(tmp_path.glob("*.tmp-*"))


def test_weights_message_loads_only_into_the_same_architecture():
    net = QNetwork((16, 16), 3, True, pool=4)
    tensors = export_weights(net)
    message = wire.decode(wire.encode("weights", incarnation=0, version=1, updates=0, arch=net.arch, checksum=wire.checksum(tensors),
                                      sent_at=0.0, tensors=tensors))
    other = QNetwork((16, 16), 3, True, pool=4)
    load_weights(other, message)
    assert all(torch.equal(a, b) for a, b in zip(net.parameters(), other.parameters()))
    with pytest.raises(ValueError, match="weights are for"):
        load_weights(QNetwork((16, 16), 3, False, pool=4), message)
    message["checksum"] = "0" * 16
    with pytest.raises(ValueError, match="checksum"):
        load_weights(other, message)


def test_learner_service_resumes_from_the_newest_checkpoint(tmp_path):
    from common.bus import Bus
    from learner.service import LearnerService

    config = TrainConfig(task="stacking-2").resolve()
    bus = Bus("resume-test")  # no endpoints: nothing to reach, nothing needed
    try:
        first = LearnerService(config, bus, str(tmp_path), torch.device("cpu"))
        env_batch = fixed_batch(np.random.default_rng(3), size=64)
        for _ in range(3):
            first.learner.update(env_batch)
        first.version = 7
        first.save()
        resumed = LearnerService(config, bus, str(tmp_path), torch.device("cpu"))
        assert resumed.learner.updates == 3 and resumed.version == 7
        for a, b in zip(first.learner.online.parameters(), resumed.learner.online.parameters()):
            assert torch.equal(a, b)
        other = TrainConfig(task="stacking-2", hidden=(32,)).resolve()
        with pytest.raises(SystemExit, match="checkpoint"):
            LearnerService(other, bus, str(tmp_path), torch.device("cpu"))
    finally:
        bus.close()


def test_a_new_run_starts_from_another_runs_saved_agent(tmp_path):
    """init_weights: online and target networks start as the saved agent's, the rest fresh;
    a missing file, a file that is no agent and another network are refused by name."""
    from common.bus import Bus
    from learner.service import LearnerService

    bus = Bus("init-weights-test")
    try:
        source = LearnerService(TrainConfig(task="stacking-3").resolve(), bus, str(tmp_path / "three"), torch.device("cpu"))
        for _ in range(2):
            source.learner.update(fixed_batch(np.random.default_rng(4), size=64))
        saved = source.save()
        config = TrainConfig(task="stacking-4", init_weights=saved).resolve()
        started = LearnerService(config, bus, str(tmp_path / "four"), torch.device("cpu"))
        assert started.learner.updates == 0 and started.version == 0
        for a, b, c in zip(source.learner.online.parameters(), started.learner.online.parameters(),
                           started.learner.target.parameters()):
            assert torch.equal(a, b) and torch.equal(a, c)
        started.save()  # its own checkpoint now wins over init_weights
        started.learner.update(fixed_batch(np.random.default_rng(5), size=64))
        started.save()
        resumed = LearnerService(config, bus, str(tmp_path / "four"), torch.device("cpu"))
        assert resumed.learner.updates == 1

        not_an_agent = tmp_path / "notes.pt"
        not_an_agent.write_text("hello")
        wider = TrainConfig(task="stacking-4", hidden=(32,)).resolve()
        for path, cfg, message in ((str(tmp_path / "absent.pt"), config, "no such file"),
                                   (str(not_an_agent), config, "not a saved agent"),
                                   (saved, wider, "mlp-32-pool4")):
            with pytest.raises(ValueError, match=message):
                LearnerService(dataclasses.replace(cfg, init_weights=path), bus, str(tmp_path / "fresh"), torch.device("cpu"))
    finally:
        bus.close()


def test_replay_frames_pooled_by_the_actor_give_the_network_the_same_input():
    """Actors pool frames before the wire; on grid-aligned frames that changes nothing."""
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 2, (5, 16, 16), dtype=np.uint8) * 255
    full = np.kron(cells, np.ones((4, 4), np.uint8))  # 64x64, every 4x4 square one value
    pooled = pool_frames(full, 4)
    np.testing.assert_array_equal(pooled, cells)
    net = QNetwork((64, 64), 3, goal_conditioned=True, pool=4)
    as_tensor = torch.from_numpy
    with torch.no_grad():
        torch.testing.assert_close(net.prepare(as_tensor(full), as_tensor(full[::-1].copy())),
                                   net.prepare(as_tensor(pooled), as_tensor(pooled[::-1].copy())))
    # Not grid-aligned: the rounded mean, within half a grey level of the exact one.
    noisy = rng.integers(0, 256, (2, 8, 8), dtype=np.uint8)
    exact = noisy.reshape(2, 4, 2, 4, 2).mean(axis=(2, 4))
    assert np.abs(pool_frames(noisy, 2) - exact).max() <= 0.5
    with pytest.raises(ValueError, match="multiple of pool 3"):
        pool_frames(noisy, 3)


def test_a_stacking_runs_frames_pool_by_a_strided_copy_to_what_averaging_gives():
    """TrainConfig.frames_cell_aligned: true exactly where the configuration check makes every
    pool x pool square one grid cell; the real environment's frames then pool the same both ways."""
    from common.config import TrainConfig
    from common.networks import pool_cell_frames

    config = TrainConfig(preset="fast", task="stacking-3").resolve()
    assert config.frames_cell_aligned
    assert not TrainConfig(preset="fast", task="grid-5").resolve().frames_cell_aligned
    assert not TrainConfig(preset="fast", task="stacking-2", network="cnn").resolve().frames_cell_aligned
    assert not dataclasses.replace(config, image_size=48).frames_cell_aligned  # 48 is not 16 cells of 4-wide squares
    env, rng = config.make_env(), np.random.default_rng(0)
    try:
        obs, _ = env.reset(seed=0)
        frames = [obs["observation"], obs["desired_goal"]]
        for _ in range(300):
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(3)))
            frames.append(obs["observation"])
            if terminated or truncated:
                obs, _ = env.reset()
                frames.append(obs["desired_goal"])
        frames = np.stack(frames)
        np.testing.assert_array_equal(pool_cell_frames(frames, config.pool), pool_frames(frames, config.pool))
        np.testing.assert_array_equal(pool_cell_frames(frames[0], config.pool), pool_frames(frames[0], config.pool))
    finally:
        env.close()


@pytest.mark.parametrize("cell_aligned", [False, True])
def test_adder_publishes_pooled_frames_and_goals(cell_aligned):
    adder = NStepAdder(1, 0.9, pool=4, cell_aligned=cell_aligned)
    frame = np.kron(np.eye(4, dtype=np.uint8) * 255, np.ones((4, 4), np.uint8))  # 16x16
    adder.reset(frame, frame.T.copy())
    adder.add(1, 0.5, frame, True, False)
    chunk = adder.chunk("a")
    assert chunk["frames"].shape == (2, 4, 4) and chunk["goal"].shape == (4, 4)
    np.testing.assert_array_equal(chunk["frames"][0], np.eye(4, dtype=np.uint8) * 255)
    assert chunk["hindsight_goals"].shape == (0, 4, 4)


@pytest.mark.parametrize("kind, goal_conditioned, size, pool, hidden, egocentric, remaining", [
    ("mlp", True, 64, 4, (64, 64), False, False), ("mlp", False, 64, 4, (64, 64), False, False),
    ("mlp", True, 7, 1, (64, 64), False, False), ("mlp", True, 16, 4, (), False, False),
    ("cnn", True, 40, 1, (64, 64), False, False), ("mlp", True, 64, 4, (64, 64), True, False),
    ("mlp", False, 64, 4, (8,), True, False), ("mlp", True, 64, 4, (16,), False, True),
    ("mlp", True, 64, 4, (64, 64), True, True)])
def test_acting_q_function_matches_the_torch_network(kind, goal_conditioned, size, pool, hidden, egocentric, remaining):
    torch.manual_seed(0)
    net = QNetwork((size, size), 3, goal_conditioned, kind=kind, pool=pool, hidden=hidden, egocentric=egocentric,
                   remaining_goal=remaining).eval()
    q = q_function(net)  # one function for every call: its per-goal cache must follow goal changes
    rng = np.random.default_rng(1)

    def torch_q(obs, goal):
        with torch.no_grad():
            return net(torch.from_numpy(obs)[None], torch.from_numpy(goal)[None])[0].numpy()

    obs, goal = (rng.integers(0, 256, (size, size), dtype=np.uint8) for _ in range(2))
    # Off-grid random images: pooling rounds to whole grey levels, so allow for that.
    np.testing.assert_allclose(q(obs, goal), torch_q(obs, goal), atol=2e-3)
    aligned = np.kron(rng.integers(0, 2, (size // pool, size // pool), dtype=np.uint8) * 255, np.ones((pool, pool), np.uint8))
    for o, g in [(aligned, aligned.T.copy()), (aligned.T.copy(), aligned.T.copy()), (aligned, aligned)]:
        np.testing.assert_allclose(q(o, g), torch_q(o, g), rtol=1e-5, atol=1e-6)
    if kind == "mlp":  # a run whose frames are cell-aligned pools them by a strided copy: the same Q-values
        net.cell_aligned = True
        q_aligned = q_function(net)
        for o, g in [(aligned, aligned.T.copy()), (aligned.T.copy(), aligned)]:
            np.testing.assert_allclose(q_aligned(o, g), torch_q(o, g), rtol=1e-5, atol=1e-6)
        net.cell_aligned = False
    goal_in_place = aligned.copy()
    q(aligned, goal_in_place)
    goal_in_place[:] = 255 - goal_in_place  # the same array, changed: must not be served from the cache
    np.testing.assert_allclose(q(aligned, goal_in_place), torch_q(aligned, goal_in_place), rtol=1e-5, atol=1e-6)
    if egocentric:  # the same goal with the moving block at other columns: one cached term per column
        for x in (0, 5, 11, 3):
            state = aligned.copy()
            state[:pool, x * pool:(x + 5) * pool] = 128
            np.testing.assert_allclose(q(state, aligned), torch_q(state, aligned), rtol=1e-5, atol=1e-6)


def test_the_remaining_goal_is_the_goal_where_no_block_is_placed_yet():
    from common.networks import remaining_goal

    goal = np.zeros((4, 6), np.float32)
    goal[3, 0:5] = goal[2, 1] = 255
    obs = np.zeros((4, 6), np.float32)
    obs[3, 0:2] = 255  # placed, in the goal
    obs[3, 5] = 255  # placed, not in the goal: nothing to build there
    obs[0, 1:3] = 128  # the moving block: not placed
    expected = goal.copy()
    expected[3, 0:2] = 0
    np.testing.assert_array_equal(remaining_goal(obs, goal), expected)
    batch = torch.from_numpy(np.stack([obs, np.zeros_like(obs)]))
    torch_remaining = remaining_goal(batch, torch.from_numpy(np.stack([goal, goal])))
    np.testing.assert_array_equal(torch_remaining[0].numpy(), expected)
    np.testing.assert_array_equal(torch_remaining[1].numpy(), goal)  # nothing placed: all of it remains
    with pytest.raises(ValueError, match="remaining goal is for GDQN's MLP, not a DQN mlp"):
        QNetwork((16, 16), 3, False, remaining_goal=True)
    with pytest.raises(ValueError, match="not a GDQN cnn"):
        QNetwork((40, 40), 3, True, kind="cnn", remaining_goal=True)
    with pytest.raises(ValueError, match="remaining_goal is for GDQN's MLP on stacking tasks"):
        TrainConfig(task="stacking-2", agent="dqn", remaining_goal=True).resolve()
    assert QNetwork((16, 16), 3, True, remaining_goal=True).body[0].in_features == 3 * 16 * 16


def test_the_egocentric_view_puts_the_moving_block_at_one_column_and_marks_the_walls():
    from common.networks import WALL, egocentric_view, moving_block_column

    obs = np.zeros((4, 6), np.float32)
    obs[0, 2:4] = 128  # the moving block, left column 2
    obs[3, :] = 255  # a structure across the floor
    assert moving_block_column(obs) == 2 and moving_block_column(np.zeros((4, 6))) == 3
    view = egocentric_view(obs, 2, WALL)
    assert view.shape == (4, 12)
    np.testing.assert_array_equal(view[0, 6:8], [128, 128])  # block's left column on column W = 6
    np.testing.assert_array_equal(view[:, :4], WALL)  # left of the scene's left wall
    np.testing.assert_array_equal(view[:, 10:], WALL)  # right of its right wall
    np.testing.assert_array_equal(view[3, 4:10], 255)
    batch = torch.from_numpy(np.stack([obs, np.roll(obs, 1, axis=1)]))
    shifts = moving_block_column(batch)
    assert shifts.tolist() == [2, 3]
    torch_view = egocentric_view(batch, shifts, WALL)
    np.testing.assert_array_equal(torch_view[0].numpy(), view)
    np.testing.assert_array_equal(torch_view[1, 0].numpy(), egocentric_view(np.roll(obs, 1, axis=1), 3, WALL)[0])
    with pytest.raises(ValueError, match="egocentric view is for the MLP"):
        QNetwork((40, 40), 3, True, kind="cnn", egocentric=True)


def test_device_choice():
    from learner.service import pick_device

    assert pick_device("cpu").type == "cpu"
    assert pick_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="--device cuda"):
            pick_device("cuda")


def test_split_batches_interleaves_rows_and_keeps_the_goals_table():
    from learner.service import split_batches

    batch = fixed_batch(np.random.default_rng(4), n=12)
    parts = split_batches(batch, 3)
    assert [len(p["actions"]) for p in parts] == [4, 4, 4]
    for i, part in enumerate(parts):
        np.testing.assert_array_equal(part["ids"], batch["ids"][i::3])
        np.testing.assert_array_equal(part["obs"], batch["obs"][i::3])
        np.testing.assert_array_equal(part["goals"][part["goal_index"]], batch["goals"][batch["goal_index"]][i::3])
    assert sorted(np.concatenate([p["ids"] for p in parts])) == list(batch["ids"])
    assert split_batches(batch, 1) == [batch]


def test_learner_service_trains_on_every_batch_of_a_request(tmp_path):
    """With batches_per_request k the learner asks for k x batch_size rows and makes k updates
    of batch_size rows from each reply."""
    import threading
    from common.bus import Bus
    from learner.service import LearnerService

    config = TrainConfig(task="stacking-2", batch_size=8, batches_per_request=3, checkpoint_every=10**6).resolve()
    bus = Bus("per-request-test")
    asked, rng = [], np.random.default_rng(5)
    replay = bus.queryable(bus.keys.sample)
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            query = replay.try_recv()
            if query is None:
                stop.wait(0.001)
                continue
            rows = wire.decode(query.payload.to_bytes(), "sample_request")["batch_size"]
            asked.append(rows)
            query.reply(bus.keys.sample, wire.encode("batch", **fixed_batch(rng, n=rows)))
            del query

    try:
        service = LearnerService(config, bus, str(tmp_path), torch.device("cpu"))
        sizes = []
        update = service.learner.update
        service.learner.update = lambda b: (sizes.append(len(b["actions"])), update(b))[1]
        threading.Thread(target=serve, daemon=True).start()
        done = threading.Event()
        threading.Thread(target=lambda: (service.run(done), stop.set()), daemon=True).start()
        deadline = time.monotonic() + 30
        while service.learner.updates < 9 and time.monotonic() < deadline:
            time.sleep(0.01)
        done.set()
        assert stop.wait(30), "the learner service did not stop"
        assert service.learner.updates >= 9 and service.learner.updates % 3 == 0
        assert set(asked) == {24} and set(sizes) == {8}
    finally:
        stop.set()
        bus.close()


def test_an_unreadable_newest_checkpoint_is_passed_over_for_the_one_before(tmp_path, caplog):
    directory = str(tmp_path / "checkpoints")
    older = checkpoint.save_checkpoint(directory, 100, {"updates": 100})
    newer = checkpoint.save_checkpoint(directory, 200, {"updates": 200})
    with open(newer, "r+b") as f:  # cut short, as a full disk or a crash of the machine leaves it
        f.truncate(1000 if os.path.getsize(newer) > 1000 else 10)
    import logging

    path, state, unreadable = checkpoint.newest_readable(directory, log=logging.getLogger("test"))
    assert (path, state["updates"], unreadable) == (older, 100, [newer])
    assert "unreadable" in caplog.text and newer in caplog.text
    with open(older, "wb") as f:
        f.write(b"not a checkpoint")
    assert checkpoint.newest_readable(directory) == (None, None, [newer, older])


def test_learner_device_bench_measures_every_network_and_batch_on_cpu(capsys, monkeypatch):
    """The GPU check script (bench/learner_device.py) runs here on CPU: one row per network and
    batch, a positive rate per device; asked for CUDA where torch sees none, it says so."""
    from bench import learner_device

    monkeypatch.setattr(learner_device, "BATCHES", (16,))
    learner_device.main(["--rounds", "1", "--seconds", "0.01", "--devices", "cpu"])
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ") and "16 |" in line]
    assert [row.split(" | ")[0][2:] for row in rows] == list(learner_device.NETWORKS)
    for row in rows:
        rates = [float(cell.replace(",", "")) for cell in row.strip(" |").split(" | ")[2:]]
        assert len(rates) == 3 and all(rate > 0 for rate in rates), row
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit, match="sees no CUDA device"):
            learner_device.main(["--devices", "cuda"])
