"""The documented examples run as written (with a tiny budget)."""
import importlib.util
import os

from tests.helpers import ROOT


def _example(name: str):
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, "docs", "examples", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_stable_baselines3_her_example_trains_on_the_dict_observations_and_plays(tmp_path):
    """SB3's DQN with its HerReplayBuffer on TargetStacking-v0 from gym.make: the Dict
    observation as it is, goals relabelled through the environment's compute_reward at every
    gradient step (past learning_starts); the saved agent loads and plays valid actions."""
    from stable_baselines3 import DQN

    example = _example("sb3_her")
    out = str(tmp_path / "agent.zip")
    model = example.train(400, out=out)
    assert model.num_timesteps >= 400
    buffer = model.replay_buffer
    assert type(buffer).__name__ == "HerReplayBuffer" and buffer.size() > 0
    assert model._n_updates > 0  # trained on relabelled batches
    env = example.make_env("paper-2", "sparse", seed=3)
    loaded = DQN.load(out, env=env)  # (a HER agent loads with its environment)
    obs, _ = env.reset(seed=3)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    action, _ = loaded.predict(obs, deterministic=True)
    assert int(action) in range(env.action_space.n)
    assert 0.0 <= example.success_rate(loaded, 2) <= 1.0
