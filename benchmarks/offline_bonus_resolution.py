"""
Why the LCB cannot rescue EPR on a narrow expert dataset: how finely does the bonus b(x, a) resolve actions?

1. The expert dataset of ``benchmarks.offline`` (SB3's SAC after ``--behaviour-steps``, its deterministic action plus
   N(0, ``--behaviour-noise``^2), ``--episodes`` episodes), built locally with Minari.
2. EPR trained offline on it for ``--gradient-steps`` updates, once per beta in ``--betas``.
3. On ``--states`` dataset transitions, b, Q = min_j Q_j and Q^ = Q - beta b are evaluated on a grid of
   ``--grid`` actions in [-1, 1] (the actor's units), with Sigma freshly rebuilt from the dataset with the current
   target f. Reported, as mean |. - a_data| over the states: the action of least bonus, of largest Q and of largest
   Q^, the actor's deterministic action; and the spread of b and of Q over the grid.

If the least-bonus action sits further from the data action than the scale of the data actions themselves, no
beta can make the LCB's actor act like the data. Prints a table and writes
``benchmarks/results/offline_bonus_resolution.json``.

    python -m benchmarks.offline_bonus_resolution
    python -m benchmarks.offline_bonus_resolution --paper-sizes --betas 50 --out benchmarks/results/...
"""

import os
import pathlib
import tempfile
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from benchmarks.offline import ENV_ID, behaviour_dataset  # the same dataset builder as the offline benchmark
from benchmarks.protocol import arguments, evaluate, paper_critic, print_table, write_json
from benchmarks.speed import PAPER_EPR  # the paper's network sizes
from sb3_epr import EPR
from sb3_epr.common.bonus import ConfidenceBonusCallback

RESULTS = pathlib.Path(__file__).parent / "results"


@th.no_grad()
def resolution(model: EPR, beta: float, states: int, grid_size: int) -> dict:
    """b, Q and Q^ over an action grid at dataset states, against the data's own action (1-D actions)."""
    policy = model.policy
    data = model.replay_buffer.sample(states)
    callback = ConfidenceBonusCallback(bonus_coef=1.0)  # only to rebuild Sigma with the current target f
    callback.init_callback(model)
    callback.refresh()
    assert callback.bonus is not None
    grid = th.linspace(-1.0, 1.0, grid_size)
    history = policy.history_features(data.observations, data.history_actions, data.history_mask)
    actor_actions = model.actor(policy.actor_input(history), deterministic=True)[:, 0]
    histories = history.repeat_interleave(grid_size, 0)
    actions = grid.repeat(states).reshape(-1, 1)
    bonus = callback.bonus(policy.phi(histories, actions, target=True)).reshape(states, -1)
    q = model.critic(policy.phi(histories, actions)).min(dim=1).values.reshape(states, -1)
    q_hat = q - beta * bonus
    data_actions = data.actions[:, 0]

    def distance(actions: th.Tensor) -> float:
        return float((actions - data_actions).abs().mean())

    return dict(
        least_bonus=distance(grid[bonus.argmin(1)]),
        largest_q=distance(grid[q.argmax(1)]),
        largest_q_hat=distance(grid[q_hat.argmax(1)]),
        actor=distance(actor_actions),
        data_action_scale=float(data_actions.abs().mean()),
        grid_step=float(grid[1] - grid[0]),
        bonus_spread=float((bonus.max(1).values - bonus.min(1).values).mean()),
        bonus_at_data_mean=float(callback.bonus(policy.phi(history, data.actions, target=True)).mean()),
        q_spread=float((q.max(1).values - q.min(1).values).mean()),
    )


def main() -> None:
    parser = arguments(__doc__, eval_episodes=10, out=RESULTS / "offline_bonus_resolution.json")
    parser.add_argument("--behaviour-steps", type=int, default=10_000)
    parser.add_argument("--behaviour-noise", type=float, default=0.1)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--betas", type=float, nargs="+", default=[0.0, 5.0, 50.0])
    parser.add_argument("--gradient-steps", type=int, default=3000)
    parser.add_argument("--states", type=int, default=300)
    parser.add_argument("--grid", type=int, default=81)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--paper-sizes", action="store_true", help="f, g 1024 x 3, d = 256, n = 1024 (slow on a CPU)")
    args = parser.parse_args()
    th.set_num_threads(1)
    os.environ.setdefault("MINARI_DATASETS_PATH", tempfile.mkdtemp(prefix="sb3_epr_minari_"))
    dataset, returns = behaviour_dataset(
        args.behaviour_steps, args.episodes, 0, "pendulum/sac-expert-v0", args.behaviour_noise
    )
    print(f"behaviour policy: {np.mean(returns):.1f} over {len(returns)} episodes")
    rows = []
    for beta in args.betas:
        sizes: dict[str, Any] = PAPER_EPR if args.paper_sizes else {}
        model = EPR(
            "MlpPolicy", ENV_ID, seed=args.seed, bonus_coef=beta, bonus_ridge=0.01, bonus_refresh_interval=500,
            **paper_critic(**sizes),  # every beta: the same critic (Sigma needs one phi)
        )
        model.learn_offline(dataset, gradient_steps=args.gradient_steps, log_interval=0)
        eval_env = gym.make(ENV_ID)
        eval_env.reset(seed=2000 + args.seed)
        mean, _ = evaluate(model, eval_env, args.eval_episodes)  # the shared protocol's evaluation
        np.random.seed(args.seed)  # the same dataset states for every beta
        rows.append(dict(beta=beta, eval_return=float(mean), **resolution(model, beta, args.states, args.grid)))
        print(f"  beta={beta:g} eval={mean:.1f}", flush=True)
    write_json(args.out, dict(args=vars(args), behaviour_return=float(np.mean(returns)), rows=rows))
    columns = ["beta", "eval_return", "least_bonus", "largest_q", "largest_q_hat", "actor", "data_action_scale",
               "bonus_spread", "bonus_at_data_mean", "q_spread"]  # fmt: skip
    formats = {"beta": "g", "eval_return": ".1f"} | {column: ".3f" for column in columns[2:]}
    print_table(rows, columns, "mean |action - data action| over dataset states (actor's units, actions in [-1, 1])", formats)


if __name__ == "__main__":
    main()
