"""`platform probe`: the Stackelberg term of one run at one checkpoint, measured densely."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from stackarena.agents.config import config_from_dict
from stackarena.agents.protocols import GameSpec
from stackarena.envs import make
from stackarena.platform.cli.common import LOOK, UsageError, out_folder
from stackarena.platform.cli.sweep import DbOption, RootOption
from stackarena.platform.core.errors import ConfigError
from stackarena.platform.core.launch import existing_store
from stackarena.platform.core.queries import probe_target
from stackarena.platform.core.store import StoreError, confined
from stackarena.platform.core.values import check_name

if TYPE_CHECKING:
    from stackarena.agents.probe import SolverRow, Spectrum


def register(app: typer.Typer) -> None:
    app.command("probe", rich_help_panel=LOOK)(probe)
    app.command("critic-check", rich_help_panel=LOOK)(critic_check)


def critic_check(
    sweep: Annotated[str, typer.Argument(help="The sweep whose critics to check.")],
    episodes: Annotated[int, typer.Option(help="Episodes of the final actors' play per run.")] = 5,
    root: RootOption = Path("arena"),
    db: DbOption = None,
) -> None:
    """Each finished run's final critic against the returns its final actors earn.

    The mean Q(s, a) over the states the final actors visit against the mean
    Monte-Carlo discounted return from those states (a critic check for games with no
    reward bound). Stored as eval/q_over_return (and eval/q_mean, eval/mc_return) at the
    run's last step; the report flags a ratio above 1.5. Rerun it: checked runs are
    skipped.

    Example: platform critic-check demo --episodes 2
    """
    from stackarena.agents.critic_metrics import FLAG_ABOVE
    from stackarena.platform.experiments.critic_check import check_critics

    try:
        check_name(sweep)
        if episodes < 1:
            raise ConfigError(f"--episodes must be ≥ 1, got {episodes}")
        url = existing_store(root, db)
        checks = check_critics(root, url, sweep, episodes, progress=typer.echo)
    except (ConfigError, StoreError) as error:
        raise UsageError(str(error)) from None
    typer.echo(f"{'run':>4} {'setting':32s} {'seed':>4} {'step':>8} {'Q mean':>9} "
               f"{'return':>9} {'Q/return':>9}")  # fmt: skip
    for c in checks:
        if c.metrics is None:
            typer.echo(f"{c.run_id:4d} {c.setting:32s} {c.seed_index:4d} {c.step:8d} {c.note}")
            continue
        flag = f"  above {FLAG_ABOVE:g}: over-estimates" if c.ratio > FLAG_ABOVE else ""
        q, g = (c.metrics.get(k, float("nan")) for k in ("eval/q_mean", "eval/mc_return"))
        typer.echo(f"{c.run_id:4d} {c.setting:32s} {c.seed_index:4d} {c.step:8d} "
                   f"{q:9.4g} {g:9.4g} {c.ratio:9.3g}{flag}")  # fmt: skip
    typer.echo("Q mean: the final critic's mean Q over the states the final actors visit; "
               "return: the mean discounted return of player 0 from them (no ratio where "
               "it is ≤ 0)")  # fmt: skip


def probe(
    sweep: Annotated[str, typer.Argument(help="The sweep of the run.")],
    run: Annotated[int, typer.Option(help="Run id (see `platform runs SWEEP`).")],
    step: Annotated[
        int | None,
        typer.Option(help="Checkpoint step with a kept state (default: the run's last)."),
    ] = None,
    batches: Annotated[int, typer.Option(help="Replay batches to probe.")] = 3,
    leader: Annotated[
        int | None,
        typer.Option(help="Who leads in the probed system (default: the run's leader, or 0)."),
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="Folder for the figure (default: ROOT/reports).")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of tables.")] = False,
    root: RootOption = Path("arena"),
    db: DbOption = None,
) -> None:
    """The follower's Hessian at a checkpoint, dense (small networks): its spectrum, the
    Rayleigh quotient of b, and every registered solver's x against the exact solves of
    its own system and of H + λI, on a few replay batches; a table and a figure.

    Example: platform probe demo --run 1 --batches 2
    """
    # (loads PyTorch: imported here so that --help does without)
    from stackarena.agents.checkpoint import CorruptCheckpointError, load_checkpoint
    from stackarena.agents.critics import load_learner, played_batches
    from stackarena.agents.maddpg import MADDPG
    from stackarena.agents.probe import probe as dense_probe
    from stackarena.agents.probe import sample_batches
    from stackarena.agents.run_files import critic_path
    from stackarena.reports.figures import probe_figure

    try:
        check_name(sweep)
        out = out_folder(out)
        if batches < 1:
            raise ConfigError(f"--batches must be ≥ 1, got {batches}")
        if leader not in (None, 0, 1):
            raise ConfigError(f"--leader: 0 or 1, got {leader}")
        target = probe_target(existing_store(root, db), sweep, run, step)
        config = config_from_dict(target["config"])
        if not hasattr(config, "cg_iters"):
            raise ConfigError(f"run {run} is {config.algo}: the probe takes MADDPG-family runs")
        actors = confined(root, target["actors"])
        state_path = actors.parent / f"state-{target['step']:09d}.pt"
        critic = critic_path(actors)
        env = make(target["env_id"], **config.env_options)
        if state_path.is_file():  # the run's own replay
            saved = load_checkpoint(state_path, target["state_sha256"])
            learner = MADDPG([config.replace(device="cpu")], GameSpec.from_env(env))
            learner.load_member_states([saved["learner"]])
            drawn = sample_batches(saved, config.batch_size, batches)
        elif critic.is_file():  # a committed result: its final networks, fresh play
            learner = load_learner(config, env, actors, critic)
            drawn = played_batches(learner, env, config.batch_size, batches, seed=config.seed)
            typer.echo(f"run {run}'s replay is not kept: batches drawn by playing its actors")
        else:
            raise ConfigError(
                f"run {run}'s state at step {target['step']} is not kept on disk, nor its critic"
            )
        who = leader if leader is not None else (config.leader if config.leader is not None else 0)
        spectra, rows = dense_probe(learner, drawn, who)
    except (ConfigError, StoreError, CorruptCheckpointError, ValueError) as error:
        raise UsageError(str(error)) from None
    label = f"{sweep} run {run} ({target['setting']}, seed {target['seed_index']})"
    lam = f"λ = {config.lam:g}" + (
        f" on the summed loss (λ/B = {config.lam_mean:g})" if config.lam_unit == "sum" else ""
    )
    where = f"{label}, step {target['step']}, player {who} leading, {lam}"
    if as_json:
        typer.echo(json.dumps({
            "run": run, "step": target["step"], "leader": who, "lam": config.lam,
            "lam_unit": config.lam_unit, "lam_mean": config.lam_mean,
            "spectra": [{k: v for k, v in s.__dict__.items() if k != "eigenvalues"}
                        for s in spectra],
            "solvers": [r.__dict__ for r in rows],
        }, indent=2))  # fmt: skip
    else:
        _echo_probe(where, spectra, rows)
    folder = out or confined(root, "reports")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"probe-{sweep}-run{run}-step{target['step']}.png"
    probe_figure(spectra, rows, f"Probe of {where}").savefig(path, dpi=110)
    typer.echo(f"wrote {path}")


def _echo_probe(where: str, spectra: list[Spectrum], rows: list[SolverRow]) -> None:
    """The probe's two tables: each batch's spectrum, then each solver's solve."""
    typer.echo(f"probe of {where}")
    typer.echo(f"{'batch':>5} {'params':>7} {'λ_min':>10} {'λ_max':>10} {'# < −λ':>7} "
               f"{'bᵀHb/‖b‖²':>10}")  # fmt: skip
    for s in spectra:
        typer.echo(f"{s.batch:5d} {s.parameters:7d} {s.lam_min:10.4g} {s.lam_max:10.4g} "
                   f"{s.below_minus_lam:7d} {s.rayleigh:10.4g}")  # fmt: skip
    typer.echo(f"{'batch':>5} {'solver':13s} {'λ_eff':>8} {'iters':>5} {'trunc':>5} "
               f"{'res own':>9} {'res true':>9} {'cos own':>8} {'cos true':>8}")  # fmt: skip
    for r in rows:
        truncated = "yes" if r.truncated else "no"
        typer.echo(f"{r.batch:5d} {r.solver:13s} {r.lam_eff:8.4g} {r.iterations:5.0f} "
                   f"{truncated:>5} {r.residual_own:9.3g} {r.residual_true:9.3g} "
                   f"{r.cosine_own:8.3f} {r.cosine_true:8.3f}")  # fmt: skip
    typer.echo(
        "λ_min, λ_max: the follower Hessian H's extreme eigenvalues; # < −λ: eigenvalues "
        "below −λ (H + λI indefinite along them); bᵀHb/‖b‖²: H's curvature along b. "
        "res own / res true: ‖A x − b‖/‖b‖ for the system the solver solves / for H + λI; "
        "cos own / cos true: x against their exact solutions; trunc: stopped short at "
        "non-positive curvature"
    )
