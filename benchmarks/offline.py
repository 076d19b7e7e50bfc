"""
Offline benchmark: EPR with the LCB (bonus subtracted) against EPR without pessimism and against the behaviour policy.

1. A behaviour policy: SB3's SAC trained for ``--behaviour-steps`` on Pendulum-v1 (partly trained).
2. A Minari dataset built locally from ``--episodes`` episodes of that policy, acting stochastically; the behaviour
   return is the mean return of those very episodes.
3. EPR trained offline on it (``learn_offline``) for ``--gradient-steps`` updates, once per beta in ``--betas``
   (beta = 0: no pessimism) and per seed; the final policy is evaluated deterministically over
   ``--eval-episodes`` episodes (the env is only stepped for that, never for training).

Every run is evaluated with the shared protocol (:class:`benchmarks.protocol.EvalProtocol`: deterministic, every
``--eval-freq`` gradient steps over ``--eval-episodes`` episodes). Prints a table, writes
``benchmarks/results/offline.json`` (:class:`benchmarks.protocol.RunResult` records, ``unit="gradient steps"``,
after every run) and ``offline.png`` (IQM over seeds, 95% CIs).

    python -m benchmarks.offline
"""

import argparse
import os
import pathlib
import tempfile
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from torch.nn import functional as F

from benchmarks.protocol import EvalProtocol, RunResult, arguments, evaluate, group_runs, plot_curves, print_table
from benchmarks.protocol import paper_critic, save_results, seed_statistics
from sb3_epr import EPR

RESULTS = pathlib.Path(__file__).parent / "results"
ENV_ID = "Pendulum-v1"


def behaviour_dataset(
    steps: int, episodes: int, seed: int, dataset_id: str, noise: float | None = None, random_episodes: int = 0
) -> tuple[object, list[float]]:
    """
    Train the behaviour SAC, then record its episodes with Minari's DataCollector.

    :param noise: None: the SAC's own stochastic actions; a float: its deterministic action plus Gaussian noise of
        this std (in the env's units), a narrower dataset
    :param random_episodes: episodes of uniformly random actions recorded after the SAC's (a mixed dataset; the
        behaviour return is then the mean over all episodes, the mixture's own return)
    """
    import minari

    behaviour = SAC("MlpPolicy", ENV_ID, seed=seed, learning_starts=500)
    behaviour.learn(steps)
    env = minari.DataCollector(gym.make(ENV_ID))
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high  # type: ignore[attr-defined]
    returns = []
    for episode in range(episodes + random_episodes):
        obs, _ = env.reset(seed=10_000 + episode)
        done, total = False, 0.0
        while not done:
            action, _ = behaviour.predict(obs, deterministic=noise is not None)
            if episode >= episodes:
                action = rng.uniform(low, high).astype(np.float32)
            elif noise is not None:
                action = np.clip(action + noise * rng.normal(size=action.shape), low, high).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    dataset = env.create_dataset(dataset_id=dataset_id, algorithm_name=f"SB3 SAC after {steps} steps",
                                 author="sb3_epr benchmarks")
    env.close()
    return dataset, returns


class BehaviourCloning:
    """
    A reference, not a baseline of the issue: an MLP (256, 256) regressing the dataset's actions on its observations.

    It shows whether the data hold a good policy that enough pessimism could recover (``predict`` as SB3's, so that
    ``evaluate_policy`` runs it).
    """

    def __init__(self, dataset: object, seed: int, steps: int = 3000):
        th.manual_seed(seed)
        episodes = list(dataset.iterate_episodes())  # type: ignore[attr-defined]
        obs = th.tensor(np.concatenate([e.observations[:-1] for e in episodes]), dtype=th.float32)
        actions = th.tensor(np.concatenate([e.actions for e in episodes]), dtype=th.float32)
        self.scale = float(np.abs(dataset.action_space.high).max())  # type: ignore[attr-defined]
        self.net = th.nn.Sequential(th.nn.Linear(obs.shape[1], 256), th.nn.ReLU(), th.nn.Linear(256, 256),
                                    th.nn.ReLU(), th.nn.Linear(256, actions.shape[1]), th.nn.Tanh())
        optimizer = th.optim.Adam(self.net.parameters(), lr=1e-3)
        generator = th.Generator().manual_seed(seed)
        for _ in range(steps):
            index = th.randint(0, len(obs), (256,), generator=generator)
            loss = F.mse_loss(self.net(obs[index]), actions[index] / self.scale)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()

    def predict(self, observation: np.ndarray, state: object = None, episode_start: object = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:
        with th.no_grad():
            return self.net(th.as_tensor(observation, dtype=th.float32)).numpy() * self.scale, None


def behaviour_cloning_run(dataset: object, seed: int, args: argparse.Namespace) -> dict:
    """
    Behaviour cloning's final policy, evaluated once with the shared protocol.

    :param dataset: the Minari dataset
    :param seed: the seed of the regression (the eval env is reset once with ``2000 + seed``)
    :param args: the command-line arguments (``eval_episodes``)
    :return: ``seed``, ``final_eval``, ``eval_std``
    """
    eval_env = gym.make(ENV_ID)
    eval_env.reset(seed=2000 + seed)
    mean, std = evaluate(BehaviourCloning(dataset, seed), eval_env, args.eval_episodes)
    print(f"  behaviour cloning seed={seed} eval={mean:.1f}", flush=True)
    return dict(seed=seed, final_eval=float(mean), eval_std=float(std))


def setting(beta: float) -> str:
    """
    The name of a beta in run keys and plots.

    :param beta: the LCB's beta (0: no pessimism)
    """
    return f"beta={beta:g}"


def offline_run(dataset: object, beta: float, seed: int, args: argparse.Namespace) -> RunResult:
    """
    EPR trained offline, evaluated with the shared protocol every ``--eval-freq`` gradient steps.

    :param dataset: the Minari dataset
    :param beta: the LCB's beta (0: no pessimism)
    :param seed: the seed of EPR (the eval env is reset once with ``2000 + seed``)
    :param args: the command-line arguments
    :return: the run, its ``timesteps`` in gradient steps; ``extra["eval_std"]`` each evaluation's std
    """
    model = EPR("MlpPolicy", ENV_ID, seed=seed, bonus_coef=beta, bonus_ridge=args.ridge,
                bonus_refresh_interval=args.refresh_interval, **paper_critic())  # every beta: the same critic
    eval_env = gym.make(ENV_ID)
    eval_env.reset(seed=2000 + seed)

    def learn(gradient_steps: int) -> None:
        model.learn_offline(dataset, gradient_steps=gradient_steps, reset_num_timesteps=False, log_interval=0)

    def on_eval(done: int, mean: float, std: float) -> None:
        print(f"  beta={beta:g} seed={seed} updates={done} eval={mean:.1f}", flush=True)

    start = time.perf_counter()
    timesteps, means, stds = EvalProtocol(args.eval_freq, args.eval_episodes).learn_and_evaluate(
        learn, model, eval_env, args.gradient_steps, on_eval
    )
    keys = ("gradient_steps", "eval_freq", "eval_episodes", "ridge", "refresh_interval")
    config = {key: getattr(args, key) for key in keys}
    return RunResult(algo=setting(beta), env=ENV_ID, seed=seed, timesteps=timesteps, mean_returns=means,
                     wall_s=time.perf_counter() - start, config={"beta": beta, **config}, unit="gradient steps",
                     extra={"eval_std": stds})


def policy_name(beta: float) -> str:
    """
    The name of a beta in the table.

    :param beta: the LCB's beta
    """
    return "EPR, no pessimism" if beta == 0 else f"EPR-LCB, beta={beta:g}"


def summarize(runs: dict[str, RunResult], behaviour: dict, cloning: list[dict]) -> list[dict]:
    """
    The table: the behaviour policy, behaviour cloning, then each beta (its last evaluation, mean and std over the
    seeds, and :func:`~benchmarks.protocol.seed_statistics`).

    :param runs: the offline runs, keyed ``beta=B@seed``
    :param behaviour: the behaviour policy's returns (``mean``, ``std``)
    :param cloning: behaviour cloning's result per seed
    :return: one row per policy
    """
    rows: list[dict[str, Any]] = [
        {"policy": "behaviour (SAC)", "final_mean": behaviour["mean"], "final_std": behaviour["std"]}
    ]
    if cloning:
        finals = [r["final_eval"] for r in cloning]
        rows.append({"policy": "behaviour cloning (ref.)", "final_mean": float(np.mean(finals)),
                     "final_std": float(np.std(finals)), "per_seed": finals})
    for group in group_runs(runs.values()).values():
        rows.append({"policy": policy_name(group[0].config["beta"]), "beta": group[0].config["beta"],
                     **seed_statistics(group), "per_seed": [r.mean_returns[-1] for r in group]})
    return rows


def main() -> None:
    parser = arguments(__doc__, seeds=[0, 1, 2], eval_freq=2_500, eval_episodes=10, out=RESULTS / "offline")
    parser.add_argument("--behaviour-steps", type=int, default=4000)
    parser.add_argument("--episodes", type=int, default=50, help="episodes of 200 steps in the dataset")
    parser.add_argument("--behaviour-noise", type=float, default=None,
                        help="record the deterministic behaviour action plus N(0, this^2) noise (default: SAC's sampling)")
    parser.add_argument("--random-episodes", type=int, default=0,
                        help="episodes of uniformly random actions added to the dataset (a mixed dataset)")
    parser.add_argument("--betas", type=float, nargs="+", default=[0.0, 1.0, 5.0])
    parser.add_argument("--ridge", type=float, default=0.01, help="lambda_b of Sigma")
    parser.add_argument("--refresh-interval", type=int, default=500, help="K of the Sigma rebuild")
    parser.add_argument("--gradient-steps", type=int, default=10_000)
    args = parser.parse_args()
    th.set_num_threads(1)
    os.environ.setdefault("MINARI_DATASETS_PATH", tempfile.mkdtemp(prefix="sb3_epr_minari_"))

    start = time.perf_counter()
    dataset, behaviour_returns = behaviour_dataset(args.behaviour_steps, args.episodes, 0, "pendulum/sac-partial-v0",
                                                   args.behaviour_noise, args.random_episodes)
    behaviour: dict[str, Any] = dict(mean=float(np.mean(behaviour_returns)), std=float(np.std(behaviour_returns)),
                     episodes=len(behaviour_returns), seconds=time.perf_counter() - start,
                     sac_mean=float(np.mean(behaviour_returns[: args.episodes])),
                     random_mean=float(np.mean(behaviour_returns[args.episodes:])) if args.random_episodes else None)
    print(f"behaviour policy: {behaviour['mean']:.1f} +- {behaviour['std']:.1f} over {len(behaviour_returns)} episodes")
    if args.random_episodes:
        print(f"  of which SAC episodes {behaviour['sac_mean']:.1f}, random-action episodes {behaviour['random_mean']:.1f}")
    runs: dict[str, RunResult] = {}
    cloning = [behaviour_cloning_run(dataset, seed, args) for seed in args.seeds]
    for seed in args.seeds:
        for beta in args.betas:
            runs[f"{setting(beta)}@{seed}"] = offline_run(dataset, beta, seed, args)
            save_results(args.out.with_suffix(".json"), runs, summarize(runs, behaviour, cloning), args=vars(args),
                         behaviour=behaviour, behaviour_cloning=cloning)

    rows = summarize(runs, behaviour, cloning)
    rows = [{**row, "per seed": " ".join(f"{x:.0f}" for x in row.get("per_seed", []))} for row in rows]
    print_table(rows, ["policy", "final_mean", "final_std", "per seed"], "final eval, mean and std over seeds")

    plot_curves(
        {f"Offline EPR on {ENV_ID}": {("no pessimism" if r[0].config["beta"] == 0 else f"LCB {name}"): r
                                      for name, r in group_runs(runs.values()).items()}},
        args.out.with_suffix(".png"),
        references={"behaviour policy": behaviour["mean"]},
    )


if __name__ == "__main__":
    main()
