"""The ``cgp-flows`` command line.

An argument a task refuses before its work begins (its ``ValueError`` / ``TypeError`` names the
argument and what was expected) ends the command with that message on one line and exit status
2, as argparse does for the arguments it checks itself (counts such as ``--seeds`` must be
>= 1); ``--traceback`` shows where it was raised instead. An error raised once a training or a
batch of jobs has begun propagates with its traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

__all__ = ["main"]


def _demo(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    import cgp_gpytorch as cg
    from cgp_gpytorch_tasks.checks import begin_work

    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    x, y, _ = cg.datasets.changing_modality(n=300, seed=args.seed)
    model = cg.SparseOMGP(x, y, num_modes=4, num_inducing=30, seed=args.seed)
    begin_work()
    start = time.perf_counter()
    history = cg.fit(model, rounds=args.rounds, progress=not args.quiet)
    seconds = time.perf_counter() - start
    grid_x = torch.linspace(0, 4, 200, dtype=torch.float64).unsqueeze(-1)
    grid_y = torch.linspace(-2.5, 2.5, 200, dtype=torch.float64)
    pred = model.predict(grid_x)
    dens = pred.log_prob(grid_y.reshape(-1, 1, 1)).exp()  # [200 y, 200 x]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.pcolormesh(grid_x[:, 0], grid_y, dens.clamp_max(4), shading="auto", cmap="Blues")
    ax.scatter(x[:, 0], y[:, 0], s=6, c="k", label="training data")
    ax.set(xlabel="state", ylabel="action", title="SparseOMGP (M = 4): predictive density")
    ax.legend(loc="upper right")
    path = os.path.join(args.out, "omgp_demo.png")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    test_x, test_y, _ = cg.datasets.changing_modality(n=300, seed=args.seed + 1)
    nll = -float(model.predict(test_x).log_prob(test_y).mean())
    summary = {"model": "SparseOMGP", "num_modes": 4, "train_seconds": seconds,
               "test_nll": nll, "final_bound": history.round_objective[-1], "figure": path}
    with open(os.path.join(args.out, "demo.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(json.dumps(summary, indent=2))
    return 0


def _reproduce(args) -> int:
    import torch

    torch.set_num_threads(1)
    args.out = args.out or f"results/{args.task}"
    if args.gate_fit_iterations is not None and args.task == "object-swiping":
        raise ValueError("`--gate-fit-iterations`: ball-shooting and grasping only, not object-swiping.")
    if args.temperature is not None and args.task != "grasping":
        raise ValueError("`--temperature`: grasping only.")
    if args.threads is not None and args.task != "grasping":
        raise ValueError("`--threads`: grasping only.")
    if args.task == "object-swiping":
        from cgp_gpytorch_tasks.object_swiping.study import run_from_args

        return run_from_args(args)
    if args.task == "grasping":
        from cgp_gpytorch_tasks.grasping.reproduce import estimate_training_time
        from cgp_gpytorch_tasks.grasping.reproduce import reproduce as reproduce_grasping

        if args.estimate:
            est = estimate_training_time(args.preset, models=args.models,
                                         batch_size=args.batch_size, progress=not args.quiet)
            total = sum(e["estimated_seconds"] for e in est.values())
            print(f"estimated training time of the {args.preset} preset: {total / 60:.1f} min")
            return 0
        reproduce_grasping(args.preset, seeds=args.seeds or 1, out=args.out, models=args.models,
                           batch_size=args.batch_size, executions=args.executions,
                           scaling=args.scaling, rnode=args.rnode, mixing=args.mixing,
                           gate_lr_ratio=args.gate_lr_ratio,
                           gate_fit_iterations=args.gate_fit_iterations, rounds=args.rounds,
                           m_steps=args.m_steps, lr_decay=args.lr_decay,
                           minibatch_bound=args.minibatch_bound,
                           full_batch_rounds=args.full_batch_rounds, workers=args.workers or 0,
                           flow_modes=args.modes, flow_noise_std=args.flow_noise_std,
                           trace=args.trace, temperature=args.temperature,
                           threads=1 if args.threads is None else args.threads,
                           ray=args.ray, demonstrations=args.demonstrations,
                           progress=not args.quiet, figures=not args.no_figures,
                           resume=args.resume)
        return 0
    if args.resume:
        raise ValueError("`--resume`: cgp-flows reproduce ball-shooting has none (grasping and "
                         "object-swiping have).")
    from cgp_gpytorch_tasks.ball_shooting.reproduce import reproduce

    reproduce(args.preset, seeds=args.seeds or 1, out=args.out, models=args.models,
              rnode=args.rnode, mixing=args.mixing, gate_lr_ratio=args.gate_lr_ratio,
              gate_fit_iterations=args.gate_fit_iterations, ray=args.ray,
              demonstrations=args.demonstrations, progress=not args.quiet)
    return 0


def _count(minimum: int):
    """An argparse type: an integer >= ``minimum``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"an integer >= {minimum}, got {value}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def _key_value(text: str) -> tuple[str, object]:
    """``--option KEY=VALUE``: the value read as JSON where it parses (numbers, lists, true),
    else kept as a string."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value


def _num_modes(text: str):
    return text if text == "auto" else int(text)


def _train(args) -> int:
    import torch

    from cgp_gpytorch_tasks.cloning import parse_selection, train

    torch.set_num_threads(args.threads)
    model_options = dict(args.option or [])
    for key, value in (("num_modes", args.num_modes), ("num_inducing", args.num_inducing),
                       ("hidden_dims", args.hidden_dims), ("mixing", args.mixing)):
        if value is not None:
            model_options[key] = value
    fit_options = {k: v for k, v in (("rounds", args.rounds), ("m_steps", args.m_steps),
                                     ("steps", args.steps), ("lr", args.lr),
                                     ("batch_size", args.batch_size)) if v is not None}
    try:
        report = train(args.dataset, model=args.model, out=args.out, model_options=model_options,
                       fit_options=fit_options,
                       observation=parse_selection(args.observation, "--observation"),
                       action=parse_selection(args.action, "--action"),
                       validation=args.validation, selection=args.selection, sticky=args.sticky,
                       min_weight=args.min_weight, seed=args.seed, resume=args.resume,
                       progress=not args.quiet)
    except FileNotFoundError as err:  # a --dataset that is not there is a refused argument
        raise ValueError(str(err)) from None
    line = (f"{report['model']} on {report['dataset']}: {report['pairs']} pairs from "
            f"{report['episodes']} episodes, trained in {report['train_seconds']:.1f} s")
    if "validation_log_prob" in report:
        line += f"; held-out mean log-density {report['validation_log_prob']:.3f}"
    print(line)
    print(f"wrote {report['policy_file']}")
    return 0


def _evaluate(args) -> int:
    import torch

    from cgp_gpytorch_tasks.cloning import evaluate, format_report

    torch.set_num_threads(args.threads)
    try:
        report = evaluate(args.policy, episodes=args.episodes, env=args.env, seed=args.seed,
                          selection=args.selection, sticky=args.sticky,
                          success_return=args.success_return, max_steps=args.max_steps,
                          out=args.out)
    except FileNotFoundError as err:  # a --policy that is not there
        raise ValueError(str(err)) from None
    print(format_report(report))
    print(f"wrote {report['file']}")
    return 0


def _demonstrations(args) -> int:
    import importlib

    module = importlib.import_module(f"tasks.{args.task.replace('-', '_')}.dataset")
    kwargs = {"seed": args.seed}
    if args.id is not None:
        kwargs["dataset_id"] = args.id
    if args.episodes is not None:
        size = "n" if args.task in ("ball-shooting", "grasping") else "n_episodes"
        kwargs[size] = args.episodes
    ds = module.write_minari_dataset(args.out, **kwargs)
    from cgp_gpytorch_tasks.demonstrations import dataset_path

    print(f"wrote the Minari dataset {ds.id} ({ds.total_episodes} episodes, {ds.total_steps} "
          f"steps) to {dataset_path(ds.id, args.out)}")
    return 0


def _add_own_demonstration_commands(sub, common) -> None:
    """``train``, ``evaluate`` and ``demonstrations``: policies from your own Minari datasets."""
    tr = sub.add_parser("train", parents=[common],
                        help="train a policy on a Minari dataset (yours or a task's)")
    tr.add_argument("--dataset", required=True,
                    help="a local Minari dataset id (under MINARI_DATASETS_PATH) or its folder")
    tr.add_argument("--model", default="CGPFlow",
                    help="CGPFlow (default), SparseOMGP, NGGP or ExactGPPolicy")
    tr.add_argument("--out", required=True, help="output folder (policy.pt, checkpoint.pt, train.json)")
    tr.add_argument("--num-modes", type=_num_modes, default=None, help="M (or 'auto')")
    tr.add_argument("--num-inducing", type=_count(1), default=None, help="inducing points per mode")
    tr.add_argument("--hidden-dims", type=int, nargs="+", default=None, help="flow layer widths")
    tr.add_argument("--mixing", default=None, choices=["constant", "state"],
                    help="mixing weights of the OMGP-based models")
    tr.add_argument("--option", type=_key_value, action="append", metavar="KEY=VALUE",
                    help="any other constructor argument of the model (value read as JSON), "
                         "e.g. --option rtol=1e-3 --option noise_std=0.1")
    tr.add_argument("--rounds", type=_count(1), default=None, help="EM rounds")
    tr.add_argument("--m-steps", type=_count(1), default=None, help="Adam steps per EM round")
    tr.add_argument("--steps", type=_count(1), default=None, help="Adam steps (GP, NGGP)")
    tr.add_argument("--lr", type=float, default=None)
    tr.add_argument("--batch-size", type=_count(1), default=None, help="M-step mini-batch size")
    tr.add_argument("--observation", default=None,
                    help="the state: dict keys 'k1,k2/inner', indices '0,2' or a slice '0:3'")
    tr.add_argument("--action", default=None, help="the action part, as --observation")
    tr.add_argument("--validation", type=float, default=None,
                    help="hold out this fraction of the episodes and report their log-density")
    tr.add_argument("--selection", default="sample", choices=["sample", "mode"],
                    help="the saved policy's action selection")
    tr.add_argument("--sticky", action="store_true",
                    help="the saved policy keeps one mode per episode while it is valid")
    tr.add_argument("--min-weight", type=float, default=0.05,
                    help="a sticky mode stays valid while its weight is at least this")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--resume", action="store_true", help="continue from --out/checkpoint.pt")
    tr.add_argument("--threads", type=_count(1), default=1, help="torch threads")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=_train)
    ev = sub.add_parser("evaluate", parents=[common],
                        help="roll a trained policy out and report return and success rate")
    ev.add_argument("--policy", required=True, help="a policy file, or the --out folder of train")
    ev.add_argument("--episodes", type=_count(1), default=20)
    ev.add_argument("--env", default=None,
                    help="a registered Gymnasium id (default: the dataset's environment)")
    ev.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i")
    ev.add_argument("--selection", default=None, choices=["sample", "mode"],
                    help="override the policy's action selection")
    ev.add_argument("--sticky", default=None, action=argparse.BooleanOptionalAction,
                    help="override the policy's sticky option")
    ev.add_argument("--success-return", type=float, default=None,
                    help="count an episode with at least this return as a success (default: "
                         "the environment's 'success' flag)")
    ev.add_argument("--max-steps", type=_count(1), default=None, help="cut every episode after this")
    ev.add_argument("--threads", type=_count(1), default=1, help="torch threads")
    ev.add_argument("--out", default=None, help="JSON report (default: evaluation.json beside the policy)")
    ev.set_defaults(func=_evaluate)
    dm = sub.add_parser("demonstrations", parents=[common],
                        help="write a task expert's demonstrations as a local Minari dataset")
    dm.add_argument("task", choices=["object-swiping", "ball-shooting", "grasping", "pendulum"])
    dm.add_argument("--out", required=True, help="Minari root folder (the dataset goes in OUT/ID)")
    dm.add_argument("--episodes", type=_count(1), default=None,
                    help="episodes (one-step tasks: demonstrations; default: the task's)")
    dm.add_argument("--seed", type=int, default=0)
    dm.add_argument("--id", default=None, help="the dataset id (default: the task's)")
    dm.set_defaults(func=_demonstrations)


def _tune(args) -> int:
    import torch

    from cgp_gpytorch_tasks.tuning import tune

    torch.set_num_threads(args.threads)
    from cgp_gpytorch_tasks.cloning import parse_selection

    report = tune(args.dataset, space=args.space, trials=args.trials, model=args.model,
                  out=args.out, ray=None if args.ray == "none" else args.ray, seed=args.seed,
                  validation=args.validation, observation=parse_selection(args.observation),
                  action=parse_selection(args.action, "--action"), metric=args.metric,
                  env=True if args.env == "dataset" else args.env, episodes=args.episodes,
                  grace=args.grace, threads=args.threads, progress=not args.quiet)
    best = report["best"]
    print(f"{report['runner']}: {len(report['trials'])} trials in {report['wall_seconds']:.1f} s")
    if best is None:
        print("no trial finished; see the errors in trials.json")
        return 1
    print(f"best: trial {best['trial']}, held-out mean log-likelihood {best['val_log_prob']:.3f}"
          f"; model {json.dumps(best['model_options'])}, fit {json.dumps(best['fit_options'])}")
    print(f"wrote {report['policy_file']}, trials.csv, trials.json and {report['figure']}")
    return 0


def _add_tune_command(sub, common) -> None:
    """``tune``: model selection on held-out episodes (:mod:`cgp_gpytorch_tasks.tuning`)."""
    tu = sub.add_parser("tune", parents=[common],
                        help="choose a model's options on held-out episodes of a Minari dataset")
    tu.add_argument("--dataset", required=True, help="a local Minari dataset id or its folder")
    tu.add_argument("--model", default="CGPFlow",
                    help="CGPFlow (default), SparseOMGP, NGGP or ExactGPPolicy")
    tu.add_argument("--space", required=True,
                    help="YAML/JSON search space: 'model' and 'fit' options, each fixed, a "
                         "choice list or {loguniform|uniform|randint: [low, high]}")
    tu.add_argument("--trials", type=int, default=16, help="configurations drawn")
    tu.add_argument("--ray", default="local",
                    help="'local' (default: a new cluster on this machine), 'auto', "
                         "'ray://host:10001', or 'none' (sequential in this process)")
    tu.add_argument("--out", required=True,
                    help="output folder (policy.pt, trials.csv/json/png); rerun to resume")
    tu.add_argument("--seed", type=int, default=0, help="search seed (split, trials, their seeds)")
    tu.add_argument("--validation", type=float, default=0.2, help="fraction of episodes held out")
    tu.add_argument("--metric", default="log_prob", choices=["log_prob", "return"],
                    help="rank by held-out log-likelihood or by rollout return (needs --env)")
    tu.add_argument("--env", default=None,
                    help="roll every finished trial's policy out: a Gymnasium id, or 'dataset'")
    tu.add_argument("--episodes", type=int, default=10, help="rollout episodes per trial")
    tu.add_argument("--grace", type=int, default=1, help="rounds before early stopping")
    tu.add_argument("--observation", default=None, help="as for cgp-flows train")
    tu.add_argument("--action", default=None, help="as for cgp-flows train")
    tu.add_argument("--threads", type=int, default=1, help="torch threads (and CPUs) per trial")
    tu.add_argument("--quiet", action="store_true", help="no progress output")
    tu.set_defaults(func=_tune)


def _temperature(text: str):
    """``--temperature``: a number, or ``validation``."""
    if text == "validation":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a number > 0 or 'validation', got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cgp-flows", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--traceback", action="store_true",
                        help="on a refused argument, the full traceback instead of a one-line error")
    demo = sub.add_parser("demo", parents=[common],
                          help="fit the OMGP on a built-in multimodal toy set and plot it")
    demo.add_argument("--out", default="results/demo", help="output folder")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--rounds", type=_count(1), default=10, help="EM rounds (paper: 10)")
    demo.add_argument("--quiet", action="store_true", help="no progress bar")
    demo.set_defaults(func=_demo)
    rep = sub.add_parser("reproduce", parents=[common],
                         help="reproduce a task's table from the paper")
    rep.add_argument("task", choices=["ball-shooting", "object-swiping", "grasping"])
    rep.add_argument("--preset", default="quick", choices=["quick", "paper", "tiny", "defaults"],
                     help="quick: minutes on a laptop CPU; paper: the paper's settings; "
                          "defaults (ball shooting): every model at the library's defaults")
    rep.add_argument("--out", default=None, help="output folder (default results/<task>)")
    rep.add_argument("--quiet", action="store_true", help="no progress output")
    rep.add_argument("--resume", action="store_true",
                     help="grasping and object-swiping: continue an earlier, interrupted run with "
                          "the same options under --out, each unfinished training from its "
                          "checkpoint (object-swiping: finished trainings are kept, and the grid "
                          "may grow: more --trainings, --modes, --tolerances or --depths)")
    shared = rep.add_argument_group("ball-shooting and grasping")
    shared.add_argument("--seeds", type=_count(1), default=None, help="independent repetitions (mean and spread)")
    shared.add_argument("--models", nargs="+", default=None, help="subset, e.g. --models OMGP CGP-Flow")
    shared.add_argument("--rnode", type=float, default=None, help="RNODE weight for the flow models")
    shared.add_argument("--mixing", default=None, choices=["constant", "state"],
                        help="mixing weights of the OMGP-based models (default: the preset's, "
                             "constant); object-swiping too")
    shared.add_argument("--gate-lr-ratio", type=float, default=None,
                        help="with --mixing state: the gate's learning rate relative to the OMGP "
                             "base's (default 0.1); object-swiping too")
    shared.add_argument("--gate-fit-iterations", type=_count(0), default=None,
                        help="with --mixing state: L-BFGS iterations fitting the gate to the "
                             "final responsibilities after training (default 0, none)")
    shared.add_argument("--batch-size", type=_count(0), default=None,
                        help="grasping: M-step mini-batch size (0 = full batch)")
    shared.add_argument("--executions", type=_count(1), default=None, help="grasping: test executions per model")
    shared.add_argument("--rounds", type=_count(1), default=None, help="grasping: EM rounds of the OMGP-based models")
    shared.add_argument("--m-steps", type=_count(1), default=None,
                        help="grasping: Adam steps per EM round of the OMGP-based models")
    shared.add_argument("--lr-decay", type=float, default=None,
                        help="grasping: learning-rate factor per EM round of the OMGP-based models "
                             "(e.g. 0.979 = 0.9 per 500 steps with --m-steps 100)")
    shared.add_argument("--minibatch-bound", default=None,  # checked by cg.settings.minibatch_bound
                        help="grasping: the OMGP bound a mini-batch M-step estimates, collapsed "
                             "(the batch's, points weighted N/B; the quick and paper presets') "
                             "or uncollapsed")
    shared.add_argument("--flow-noise-std", type=float, default=None,
                        help="grasping: initial noise σ of the CGP-Flow base (paper preset 0.1)")
    shared.add_argument("--trace", default=None, choices=["auto", "exact", "hutchinson"],
                        help="grasping: the flow models' trace estimator in training solves "
                             "(default: auto, exact for D <= 4)")
    shared.add_argument("--temperature", default=None, type=_temperature,
                        help="grasping: execute every policy at this sampling temperature (each "
                             "base component's standard deviation times it; default 1), or "
                             "'validation' to choose it per training on validation executions")
    shared.add_argument("--threads", type=_count(1), default=None,
                        help="grasping: torch threads of each training (default 1; CPU seconds "
                             "then count every thread)")
    shared.add_argument("--scaling", default=None, choices=["task", "standardize"],
                        help="grasping: the units the models learn in (default: the preset's, task)")
    shared.add_argument("--estimate", action="store_true",
                        help="grasping: only extrapolate the preset's training times from a few "
                             "timed steps")
    shared.add_argument("--full-batch-rounds", type=_count(0), default=None,
                        help="grasping: the last K EM rounds of the mini-batched models take "
                             "full-batch M-steps (default 0)")
    swipe = rep.add_argument_group("object-swiping study")
    swipe.add_argument("--trainings", type=_count(1), default=None, help="trainings per cell (default: the preset's)")
    swipe.add_argument("--workers", type=_count(0), default=None,
                       help="parallel processes (0 = serial); also grasping's (model, seed) trainings")
    swipe.add_argument("--ray", default=None,
                       help="run the trainings as Ray tasks: 'local' (a new cluster here), 'auto' "
                            "or 'ray://host:10001' (an existing one); all three tasks")
    swipe.add_argument("--context", default="spawn", choices=["spawn", "forkserver"])
    swipe.add_argument("--encoding", default="mask", choices=["mask", "one_hot", "index"],
                       help="the condition h: which objects remain")
    swipe.add_argument("--modes", type=_count(1), nargs="+", default=None,
                       help="CGP-Flow M values (grasping: the CGP-Flow rows, default 2 3)")
    swipe.add_argument("--tolerances", type=float, nargs="+", default=None)
    swipe.add_argument("--depths", type=_count(1), nargs="+", default=None)
    swipe.add_argument("--episodes", type=_count(1), default=None, help="evaluation episodes per training")
    swipe.add_argument("--no-nggp", action="store_true")
    swipe.add_argument("--report", action="store_true",
                       help="object-swiping: train nothing; summarise the trainings of the grid "
                            "that --out/cells.jsonl already holds (also while a run is going)")
    swipe.add_argument("--data-seed", type=int, default=0)
    swipe.add_argument("--demonstrations", default=None,
                       help="train on this local Minari dataset (id or folder, e.g. from "
                            "cgp-flows demonstrations TASK) instead of the preset's demonstrations")
    swipe.add_argument("--seed", type=int, default=0)
    swipe.add_argument("--no-figures", action="store_true", help="also grasping's")
    rep.set_defaults(func=_reproduce)
    _add_own_demonstration_commands(sub, common)
    _add_tune_command(sub, common)
    return parser


def main(argv: list[str] | None = None) -> int:
    from cgp_gpytorch_tasks.checks import reset_work, work_begun

    parser = build_parser()
    args = parser.parse_args(argv)
    reset_work()
    try:
        return args.func(args)
    except (ValueError, TypeError) as err:
        if args.traceback or work_begun():
            raise
        parser.exit(2, f"{parser.prog} {args.command}: error: {err}\n"
                       f"(--traceback shows where it was raised)\n")


if __name__ == "__main__":
    sys.exit(main())
