"""Algorithm 1 in one process: `navctl train --serial`.

Per env step (navctl.common.algorithm.rollout): the agent acts (random in the seed
phase), the transition goes to the active sub-policy's ring, that sub-policy
is updated `replay_ratio` times (on average: 0.25 is one update every fourth
step); finished N-step segments go to the master ring (Eq. 8). At
each episode end the master is updated 30 times (Table I), or `master_ratio`
times per segment the episode added. Evaluation (deterministic policy, greedy master) every `eval_every`
steps on its own env instance; checkpoints at the first episode end after
every `checkpoint_every` steps and at the end, so a resumed run starts a fresh
episode with exactly the saved counters.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from navctl.common import runfolder
from navctl.common.algorithm import checkpoint
from navctl.common.algorithm.agent import AgentPolicy
from navctl.common.algorithm.config import TrainConfig
from navctl.common.algorithm.rollout import run_episode
from navctl.common.evaluation import EVAL_SEED, EvalResult, run_episodes
from navctl.common.sim.env import UAVNavEnv
from navctl.learner.core import HTARADrQ
from navctl.learner.metrics import Metrics


def evaluate(algo: HTARADrQ, env: UAVNavEnv, episodes: int, seed: int = EVAL_SEED) -> EvalResult:
    return run_episodes(env, AgentPolicy(algo.make_agent(seed)), episodes, seed)


def train_serial(cfg: TrainConfig, env_name: str, out: Path, seed: int = 0, resume: bool = False,
                 log: Callable[[str], None] = print, stop: Callable[[], bool] = lambda: False) -> HTARADrQ:
    out = Path(out)
    algo = HTARADrQ(cfg, seed)
    if resume:
        state = algo.load(out)
        log(f"resumed {checkpoint.resolve(out)} at step {algo.counters.env_steps}, "
            f"replay of {algo.replay.transitions} transitions")
    else:
        runfolder.create(out, cfg, env_name, seed, "serial")
        state = {}
    log(algo.replay.describe())
    env = UAVNavEnv(env_name, layouts=cfg.layouts, **cfg.env_options())
    eval_env = UAVNavEnv(env_name, **cfg.env_options())
    c = algo.counters
    metrics = Metrics(out, total=cfg.total_steps, seed_steps=cfg.seed_steps, log=log, start_step=c.env_steps,
                      start_updates=sum(c.sub_updates))
    agent = algo.make_agent(seed)
    if "agent_rng" in state:
        agent.rng.bit_generator.state = state["agent_rng"]
    next_eval = state.get("next_eval", cfg.eval_every)
    next_ckpt = (c.env_steps // cfg.checkpoint_every + 1) * cfg.checkpoint_every

    def mode() -> tuple[str, float]:
        return ("random" if c.env_steps < cfg.seed_steps else "explore"), algo.epsilon()

    def progress() -> None:
        metrics.progress(c.env_steps, c.episodes, sum(c.sub_updates), algo.epsilon(), algo.data_shares())

    credit = state.get("update_credit", 0.0)  # updates owed, `replay_ratio` more after each step
    master_credit = state.get("master_credit", 0.0)  # master updates owed (TrainConfig.master_owed)

    def after_step(d) -> None:
        nonlocal next_eval, credit
        random_phase = c.env_steps < cfg.seed_steps
        c.env_steps += 1
        if not random_phase:
            credit += cfg.replay_ratio
            while credit >= 1.0:
                credit -= 1.0
                metrics.add_update(algo.update_sub(algo.sub_for_update(d.sub_policy)))
        if c.env_steps >= next_eval:
            next_eval += cfg.eval_every
            metrics.eval(c.env_steps, evaluate(algo, eval_env, cfg.eval_episodes))
        if metrics.due():
            progress()

    def saved() -> dict:
        return {"agent_rng": agent.rng.bit_generator.state, "next_eval": next_eval, "update_credit": credit,
                "master_credit": master_credit}

    while c.env_steps < cfg.total_steps and not stop():
        segments = algo.replay.master.added if algo.replay.master is not None else 0
        ep = run_episode(env, agent, algo.replay, seed * 1_000_003 + c.episodes, mode, after_step,
                         cfg.greedy_episode(c.episodes))
        if cfg.algo.hierarchical and c.env_steps >= cfg.seed_steps:
            master_credit += cfg.master_owed(1, algo.replay.master.added - segments)
            times = int(master_credit)
            master_credit -= times
            metrics.add_update(algo.update_master(times))
        c.episodes += 1
        metrics.episode(c.env_steps, c.episodes, ep.ret, ep.info["outcome"], ep.info["step"])
        if c.env_steps >= next_ckpt or c.env_steps >= cfg.total_steps:
            next_ckpt = (c.env_steps // cfg.checkpoint_every + 1) * cfg.checkpoint_every
            algo.save(out, saved())
    progress()
    if stop():
        algo.save(out, saved())
        log(f"stopped: checkpoint at step {c.env_steps} -> {checkpoint.resolve(out)}")
    elif c.env_steps >= cfg.total_steps:
        log(f"done: checkpoint at step {c.env_steps} -> {checkpoint.resolve(out)}")
    metrics.close()
    env.close()
    eval_env.close()
    return algo

