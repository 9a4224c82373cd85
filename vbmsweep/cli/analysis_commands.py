"""The commands that analyse a dataset or search the parameter space: ``map``, ``compare``,
``falsify``, ``audit``, ``refine``, ``energy-report``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .common import (
    CliError,
    check_confirm_limits,
    check_dataset_folder,
    check_writable_dir,
    check_writable_file,
    input_names,
    jsonable,
    parse_floats,
    parse_sets,
    parse_where,
    thresholds_from_args,
    tolerances_from_args,
    z_max_from_args,
)


def cmd_map(args) -> int:
    from ..analysis.compare import run_table
    from ..sweep.store import load
    from ..viz.maps import check_map_request, map_figure
    from ..viz.plots import save_figure

    check_dataset_folder(args.dataset, "map")
    check_writable_file(args.out, "--out")
    try:
        check_map_request(args.metric, args.agg)
        where = parse_where(args.where)
        table = run_table(load(args.dataset), thresholds_from_args(args), z_max_m=args.z_max_m)
        fig = map_figure(table, x=args.x, y=args.y, facet=args.facet, metric=args.metric, agg=args.agg, where=where)
        if args.facet and args.facet in table:
            from ..viz.maps import MAX_FACETS, facet_left_out

            left = facet_left_out(table[args.facet].to_numpy(float), MAX_FACETS)
            if left:
                print(f"vbmsweep: map: --facet {args.facet}: {len(left)} values not shown (at most {MAX_FACETS} panels): "
                      + ", ".join(f"{v:g}" for v in left), file=sys.stderr)
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        save_figure(fig, out)
    except (ValueError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from None
    print(out)
    return 0


def compare_line(variant: str, r: dict) -> str:
    """One variant's summary as compare.md states it: sampled counter-examples at the dataset's ts,
    the continuous-time verdicts apart (confirmed / cleared / unresolved per conclusion), each rate
    with its one-sided 95 % upper bound; "no covered runs" where there are none."""
    if not r["covered"]:
        return f"{variant}: no covered runs (the theorem says nothing about these runs)"
    line = (f"{variant}: {r['covered']} covered; at the dataset's ts (sampled) 3(a) broken {r['counterexamples_3a']}, "
            f"3(b) {r['counterexamples_3b']}, unbounded {r['unbounded']}: {r['counterexamples']} counter-examples, "
            f"rate < {r['rate_upper95']:.3g}")
    if "verdicts" in r:
        parts = [f"{c} {n['confirmed']}/{n['cleared']}/{n['unresolved']}" for c, n in r["verdicts"].items()]
        line += (f"; continuous time, confirmed/cleared/unresolved: {', '.join(parts)}; confirmed counter-examples "
                 f"{r['confirmed']}, rate < {r['confirmed_rate_upper95']:.3g}")
    else:
        line += "; not re-checked in continuous time (--no-confirm)"
    return line + " (one-sided 95 %)"


def cmd_compare(args) -> int:
    from .. import use_cpu_devices
    from ..viz.compare_report import report

    check_confirm_limits(args, "max_confirm", "max_confirm_fine")
    check_dataset_folder(args.dataset, "compare")
    if args.out_dir is not None:
        check_writable_dir(args.out_dir, "--out-dir")
    use_cpu_devices(args.devices)
    try:
        path, rep, cex = report(args.dataset, args.out_dir, tolerances_from_args(args), confirm=not args.no_confirm,
                                max_confirm=args.max_confirm, progress=not args.no_progress,
                                z_max=z_max_from_args(args))
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    if args.json:
        keep = ["run_id", *[k for k in cex.columns if k in input_names()], "e_alpha_m", "growth_3a_m",
                "growth_3b_n", "confirmed", "reproduce"]
        keep += [k for k in cex.columns if k.startswith(("counterexample_", "confirmed_", "verdict_", "covered_ct_"))
                 or k.endswith(("_ct", "_ct_unc_m", "_ct_unc_n"))]
        records = cex[[k for k in dict.fromkeys(keep) if k in cex]].to_dict("records")
        rep = {**rep, "report": str(path),
               "counterexamples": [{k: jsonable(v) for k, v in r.items()} for r in records]}
        print(json.dumps(rep))
    else:
        for v in ("paper", "consistent", "repaired"):
            print(compare_line(v, rep[v]))
        print(path)
    return 0


def cmd_falsify(args) -> int:
    from .. import use_cpu_devices
    from ..analysis.falsify import Search, falsify, search_from_experiment, write
    from ..sweep.config import ConfigError, load

    use_cpu_devices(args.devices)
    if args.budget < 48:
        raise CliError(f"--budget = {args.budget} must be at least 48 simulations (16 per conclusion)")
    check_writable_dir(args.out or f"results/falsify-{args.variant}", "--out")
    try:
        exp = load(args.experiment) if args.experiment else None
        search = search_from_experiment(exp) if exp else Search()
        search = Search(search.box, search.base, tolerances_from_args(args))
    except (ConfigError, ValueError) as exc:
        raise CliError(str(exc)) from None

    evaluated, worst = falsify(search, variant=args.variant, budget=args.budget, seed=args.seed,
                               progress=not args.no_progress)
    out = Path(args.out or f"results/falsify-{args.variant}")
    meta = {"variant": args.variant, "budget": str(args.budget), "seed": str(args.seed),
            "search_box": json.dumps(search.box), "search_base": json.dumps(search.base),
            "experiment": exp.text if exp else ""}
    write(evaluated, worst, out, meta)
    res = {"variant": args.variant, "evaluated": int(len(evaluated)),
           "covered": int(evaluated[f"covered_{args.variant}"].sum()), "box": search.box, "base": search.base,
           "worst": worst, "dataset": str(out)}
    if args.json:
        print(json.dumps(res, default=float))
    else:
        print(f"{res['evaluated']} runs evaluated ({res['covered']} covered, variant {args.variant}); "
              f"dataset {out}/evaluated.parquet")
        for c, w in worst.items():
            if w is None:
                print(f"  {c}: no covered run breaks it")
            else:
                print(f"  {c}: worst violation {w['violation']:.4g} at |E(alpha)| = {w['e_alpha_m']:.3g} m, "
                      f"{'confirmed in continuous time' if w['confirmed'] else 'NOT confirmed in continuous time'}\n"
                      f"      {w['reproduce']}")
    return 0


def cmd_audit(args) -> int:
    from ..engine.params import validate_value

    check_writable_file(args.md, "--md")
    from ..analysis.audit import (
        MARGIN_COLUMNS,
        SUMMARY_COLUMNS,
        audit_table,
        markdown_table,
    )

    sets, start = parse_sets(args.set or [])
    if start != "trimmed":
        raise CliError("audit --set start: the proof's trajectory starts at rest with F_net(0) = 0 (trimmed); "
                       "audit takes no other start")
    sampled = args.ts_s is not None
    base = {"b_n": 0.035, "a_m": 0.5, "z_ref_m": 50.0, "ts_s": args.ts_s if sampled else 0.01,
            "horizon_s": args.horizon_s, **sets}
    runs = [{**base, "u_switch_v": u, "e0_m": e} for u in parse_floats(args.u_switch_v, "--u-switch-v")
            for e in parse_floats(args.e0_m, "--e0-m")]
    for r in runs:
        for k, v in r.items():
            validate_value(k, v)
    df = audit_table(runs, ts_sampled=sampled)
    if args.json:
        print(df.to_json(orient="records"))
        return 0
    how = (f"measured: the run sampled at ts = {base['ts_s']:g} s" if sampled else
           "measured: the continuous-time trajectory (the proof's setting)")
    text = (f"## Proof steps against the trajectory ({how})\n\n" + markdown_table(df, SUMMARY_COLUMNS) +
            f"\n## Condition (i)/(ii) margins [m], split by proof step ({how})\n\n" + markdown_table(df, MARGIN_COLUMNS))
    if args.md:
        from ..sweep.store import write_text_atomic

        write_text_atomic(args.md, text)
        print(args.md)
    else:
        print(text)
    return 0


def cmd_refine(args) -> int:
    from .. import use_cpu_devices
    from ..analysis.refine import refine_experiment
    from ..sweep.config import ConfigError, load

    use_cpu_devices(args.devices)
    try:
        exp = load(args.experiment)
    except ConfigError as exc:
        raise CliError(str(exc)) from None
    check_writable_dir(args.out or f"{exp.output}-critical", "--out")
    try:
        out = refine_experiment(exp, out=args.out, tol_v=args.tol_v, th=thresholds_from_args(args),
                                criterion=args.criterion, progress=not args.no_progress)
    except (ConfigError, ValueError) as exc:
        raise CliError(str(exc)) from None
    print(f"critical U_switch dataset: {out}")
    return 0


def cmd_energy_report(args) -> int:
    from .. import use_cpu_devices
    from ..analysis.energy import REFERENCE
    from ..viz.energy_report import report

    if args.budget < 16:
        raise CliError(f"--budget = {args.budget} must be at least 16 runs per tuning")
    check_dataset_folder(args.dataset, "energy-report")
    if args.out_dir is not None:
        check_writable_dir(args.out_dir, "--out-dir")
    use_cpu_devices(args.devices)
    ref = dict(REFERENCE)
    for k, v in parse_where(args.reference).items():
        if k not in ref:
            raise CliError(f"--reference {k}: one of {', '.join(ref)}")
        ref[k] = v
    try:
        print(report(args.dataset, args.out_dir, ref, tune=args.tune, budget=args.budget, seed=args.seed,
                     progress=not args.no_progress, fairness=not args.no_fairness))
    except (ValueError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from None
    return 0


