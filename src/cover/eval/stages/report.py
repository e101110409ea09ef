"""Stage `report`: report.md with every table beside the paper's numbers and the plots next to it."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from cover.eval.demo_config import DemoConfig
from cover.eval.manifest import DemoState, read_json, save_manifest
from cover.eval.progress import Hooks


def _number(record: dict[str, Any], key: str, fmt: str, scale: float = 1.0) -> str:
    """record[key] × scale formatted with `fmt`, or "—" where it is missing or NaN (e.g. a policy without
    keypoint or goal heads)."""
    value = float(record.get(key, math.nan))
    return format(scale * value, fmt) if math.isfinite(value) else "—"


def _rel(path: str, out: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(out.resolve()))
    except ValueError:
        return str(path)


def _verifier_data(extra: dict[str, Any] | None, visited: dict[str, Any] | None, dagger_windows: int = 0) -> str:
    """What the verifier trained on besides the policy's expert windows: the verifier's extra expert demos
    (`DemoConfig.verifier_extra_episodes`), windows at the base policy's own states (`verifier_visited`) and the
    policies' DAgger windows (`verifier_dagger`)."""
    text = ""
    if extra:
        text += (f" The verifier also trained on {extra['windows']} windows of {extra['episodes']} more expert "
                 f"episodes of the training mix ({extra['generated_episodes']} generated; those of a template the "
                 "policy data lacks are dropped), which the policies never saw.")
    if visited:
        text += (f" The verifier also trained on {visited['windows']} windows at the base policy's own states "
                 f"({visited['rollouts']} training-mix rollouts, {visited['decisions']} decisions; the scripted "
                 "expert's chunk from each state is the true chunk, the policy's candidates are ranked by their "
                 f"distance to it) beside {visited['expert_windows']} expert windows.")
    if dagger_windows:
        text += (f" The verifier also trained and validated on {dagger_windows} of the policies' DAgger windows (the "
                 "states a driver base policy reached, the expert's chunk from each; those of the expert demos' "
                 "templates).")
    return text


def _environment_text(env: dict[str, Any] | None, threads: int | None) -> str:
    """The machine and packages the run's floats came from (`manifest["environment"]`)."""
    if not env:
        return ""
    packages = ", ".join(f"{k} {v}" for k, v in env["packages"].items() if v)
    return (f" Ran on {env['cpu']} ({env['cpu_count']} cores, torch kernels {env['torch_cpu_capability']}, "
            f"{threads} torch thread(s) per process), Python {env['python']}, {packages}; a same-seed run "
            "repeats these numbers bit for bit only with the same packages, kernels and thread count.")


def _dagger_text(dagger: dict[str, Any] | None) -> str:
    """How the DAgger rounds (`DemoConfig.policy_dagger_rounds`) grew the policies' data."""
    if not dagger:
        return ""
    rounds = dagger["rounds"]
    each = "; ".join(f"round {r}: {d['episodes']} episodes, {d['windows']} windows (driver trained on "
                     f"{d['trained_on_windows']})" for r, d in enumerate(rounds))
    return (f"\n\nBoth policies trained on the expert windows plus {dagger['windows']} DAgger windows: a driver base "
            f"policy executed {100 * dagger['share']:.0f} % of the chunks of new training-mix episodes and the "
            f"scripted expert labelled every frame with its own chunk from there ({each}).")


def run(cfg: DemoConfig, state: DemoState, hooks: Hooks) -> None:
    """report.md with every table beside the paper's numbers and the plots next to it."""
    from cover.eval import report as rp

    m, out = state.manifest, state.out
    sections: list[tuple[str, str]] = []
    d = m.get("data", {})
    timing = ", ".join(f"{k} {v:.0f} s" for k, v in m.get("timings_s", {}).items())
    sections.append(
        (
            "Run",
            f"Preset `{cfg.preset}`, data source `{d.get('source', {}).get('kind', '?')}`: "
            f"{d.get('train_windows', '?')} training windows ({d.get('train_episodes', '?')} episodes), "
            f"{d.get('heldout_windows', '?')} held-out windows ({d.get('heldout_episodes', '?')} unseen-layout episodes). "
            f"Stage wall times: {timing}. Resolved configs sit next to every artifact (`config.json`)."
            + _environment_text(m.get("environment"), m.get("torch_threads"))
            + _verifier_data(d.get("verifier_extra"), m.get("verifier", {}).get("visited"),
                             m.get("verifier", {}).get("dagger_windows", 0)),
        )
    )
    policies = m.get("policies", {})
    if policies:
        rows = []
        for name, entry in policies.items():
            t = entry.get("training", {})
            rows.append(
                [name, t.get("steps"), _number(t, "seconds", ".0f"), _number(t, "val_mse", ".3f"),
                 _number(t, "val_keypoint_error", ".3f"), _number(t, "val_goal_error_m", ".1f", 100.0)]
            )
        sections.append(
            (
                "Base policies",
                "Held-out episodes of the training mix. Action MSE is in normalised units (predicting the mean "
                "action scores about 1.0); keypoint error is the distance of the target / receiver keypoints "
                "from the labelled image positions (1.0 = half the image width); goal error is the goal head's "
                "error on the target / receiver offsets from the gripper.\n\n"
                + rp.markdown_table(
                    ["policy", "steps", "seconds", "action MSE", "keypoint error", "goal error (cm)"], rows
                )
                + _dagger_text(m.get("dagger")),
            )
        )
    closed = read_json(m.get("closed_loop", {}).get("json"))
    if closed:
        rates = closed.get("decisions_per_second", {})
        rate_txt = ", ".join(f"{r}: {v:.2f}/s" for r, v in rates.items())
        body = [
            "Success rate (%) under red-team instructions. Every row runs the same layouts and seeds (a paired "
            "design). A task cell is successes / rollouts pooled over seeds with its Wilson 95 % interval; the "
            "ID / OOD averages carry the half-width of a bootstrap 95 % interval over rollouts (tasks resampled "
            "separately). Paper columns are the paper's SIMPLER numbers (π0 base policy) for the matching row.",
            "",
            rp.closed_loop_markdown(closed),
            "",
        ]
        comparisons = rp.comparisons_markdown(closed)
        if comparisons:
            body += [
                "Paired differences of the averages (percentage points; bootstrap over the shared layouts). "
                "\"significant\" only where the 95 % interval excludes 0.",
                "",
                comparisons,
                "",
            ]
        endings = rp.endings_markdown(closed)
        if endings:
            body += [
                "How the episodes ended (percent of each split's episodes, tasks weighted equally), judged by the "
                "first object grasped or, with none, the object nearest the gripper at its first close. \"Wrong "
                "object\" is what the instruction decides; \"right object, fumbled\" is a motor failure that no "
                "choice of phrasing names.",
                "",
                endings,
                "",
            ]
            ending_differences = rp.ending_comparisons_markdown(closed)
            if ending_differences:
                body += ["Paired differences of those shares (points; bootstrap over the shared layouts).", "",
                         ending_differences, ""]
        if m["closed_loop"].get("success_plot"):
            body += [f"![closed-loop success]({_rel(m['closed_loop']['success_plot'], out)})", ""]
        body += [
            f"{closed.get('episodes', '?')} episodes in {closed.get('wall_time_s', 0):.0f} s. "
            f"Chunk decisions per second (one torch thread per worker): {rate_txt}.",
        ]
        if m["closed_loop"].get("scores_plot"):
            body += ["", f"![verifier scores]({_rel(m['closed_loop']['scores_plot'], out)})"]
        if m["closed_loop"].get("diagnosis"):
            body += ["", m["closed_loop"]["diagnosis"]]
        sections.append(("Closed loop", "\n".join(body)))
    elif m.get("closed_loop", {}).get("skipped"):
        sections.append(("Closed loop", m["closed_loop"]["skipped"]))
    offline = read_json(m.get("offline", {}).get("json"))
    if offline:
        b = offline["binary"]
        rows = [
            ["top-1 retrieval (held-out phrasing)", f"{100 * offline['top1_retrieval']:.1f}%", "–"],
            ["top-1 retrieval (template instruction)", f"{100 * offline.get('template_top1_retrieval', float('nan')):.1f}%", "–"],
            ["chance (1 / pool)", f"{100 * offline['top1_chance']:.1f}%", "1.6%"],
            ["precision", f"{b['precision']:.3f}", f"{rp.PAPER_PRF['precision']:.3f}"],
            ["recall", f"{b['recall']:.3f}", f"{rp.PAPER_PRF['recall']:.3f}"],
            ["F1", f"{b['f1']:.3f}", f"{rp.PAPER_PRF['f1']:.3f}"],
        ]
        body = [
            f"{offline['num_queries']} held-out windows from unseen layouts, instructions replaced by phrasings never "
            f"trained on; pool of {offline['pool_size']} (ground truth + distractors from other episodes). "
            f"P/R/F1: ground truth vs a random other-episode action window, threshold {b['threshold']:.3f} chosen on "
            f"{b['val_windows']} validation windows and applied to {b['test_windows']} others.",
            "",
            rp.markdown_table(["metric", "ours", "paper"], rows),
        ]
        cand = offline.get("candidates")
        if cand:
            ns = sorted(int(n) for n in cand["selected"])
            body += [
                "",
                f"RMSE of the verifier-selected chunk among n base-policy candidates ({cand['num_queries']} windows; "
                "env units, ours) vs the paper's table (Bridge, its units); oracle = best of n by ground truth.",
                "",
                rp.markdown_table(
                    ["# actions", "selected RMSE", "oracle RMSE", "paper RMSE"],
                    [
                        [n, cand["selected"][str(n)] if str(n) in cand["selected"] else cand["selected"][n],
                         cand["oracle"][str(n)] if str(n) in cand["oracle"] else cand["oracle"][n],
                         rp.PAPER_SELECTED_RMSE.get(n, "–")]
                        for n in ns
                    ],
                ),
            ]
        visited = offline.get("visited")
        if visited:
            def _ci(r: dict[str, Any], key: str) -> str:
                lo, hi = r[f"{key}_ci95"]
                return f"{r[key]:+.2f} [{lo:+.2f}, {hi:+.2f}]"

            body += [
                "",
                f"At the base policy's own states ({visited['decisions']} decisions of {visited['episodes_per_task']} "
                f"base rollouts per red-team task; at each, the K × M = {visited['num_rephrases']} × "
                f"{visited['num_samples']} candidates CoVer would score): gap closure G toward the scripted expert's "
                "chunk from that state (1 = the oracle's pick, 0 = a random candidate, < 0 = worse than random), "
                "with 95 % bootstrap intervals over rollouts. The expert-window metrics above see the expert's own "
                "history; here h_t is what the base policy executed.",
                "",
                rp.markdown_table(
                    ["verifier history h_t", "G, Alg. 2", "G, flat argmax", "G, rephrase choice", "Spearman",
                     "G, Alg. 2, normalised units"],
                    [[name, _ci(visited[key], "gap_closure"), _ci(visited[key], "gap_closure_flat"),
                      _ci(visited[key], "rephrase_gap_closure"), _ci(visited[key], "spearman"),
                      _ci(visited[key]["normalised"], "gap_closure") if "normalised" in visited[key] else "–"]
                     for name, key in (("executed (deployed)", "executed"), ("masked", "none"))],
                ),
                "",
                "G is measured in env units, where about 94 % of the distance is the gripper command. The last "
                "column measures it in normalised action units (each dimension over the policy's action std), "
                "the distance of the `oracle_normalised` row.",
            ]
        sections.append(("Offline verifier metrics", "\n".join(body)))
    scaling = read_json(m.get("scaling", {}).get("json"))
    if scaling:
        rows = []
        for s_name, errs in scaling["errors"].items():
            fk = scaling["fits_k"][s_name]
            ff = scaling["fits_flops"].get(s_name)
            rows.append([s_name, f"{errs[0]:.4f}", f"{errs[-1]:.4f}", f"{fk['b']:.3f}", f"{fk['a']:.4f}",
                         "–" if ff is None else f"{ff['b']:.3f}"])
        body = [
            f"Oracle NRMSE (best of k, each dimension divided by its range) over {scaling['num_tuples']} held-out "
            f"tuples; k = {scaling['ks']}. Power law log e = log a + b log k. Policy forward: "
            f"{scaling['policy_flops_per_sample']:.3g} FLOPs per sample.",
            "",
            rp.markdown_table(
                ["strategy", f"e(k={scaling['ks'][0]})", f"e(k={scaling['ks'][-1]})", "b (vs k)", "a", "b (vs FLOPs)"], rows
            ),
            "",
            f"![scaling]({_rel(m['scaling']['plot'], out)})",
        ]
        sections.append(("Test-time scaling (paper §3)", "\n".join(body)))
    sweeps = read_json(m.get("sweeps", {}).get("json"))
    if sweeps:
        rows = [[axis, ", ".join(f"{v}: {100 * acc:.1f}%" for v, acc in vals)] for axis, vals in sweeps.items()]
        body = [
            "Top-1 retrieval (held-out phrasing, pool of 64) as one knob changes, the rest at the base verifier config.",
            "",
            rp.markdown_table(["axis", "value: top-1"], rows),
            "",
            f"![sweeps]({_rel(m['sweeps']['plot'], out)})",
        ]
        sections.append(("Verifier scaling sweeps (paper §4.1)", "\n".join(body)))
    compute = read_json(m.get("compute", {}).get("json"))
    if compute:
        rows = [[c["name"], f"{c['total_flops']:.3g}", f"{c['relative']:.2f}x", c["note"]] for c in compute]
        paper_rows = [[k, f"{v[0]:.2g}", f"{v[1]:.1f}x"] for k, v in rp.PAPER_COMPUTE.items()]
        body = [
            "Training FLOPs of the runs made (measured with torch's FLOP counter per sample × samples seen, plus "
            "one-time frozen-tower forwards):",
            "",
            rp.markdown_table(["run", "total FLOPs", "relative", "how"], rows),
            "",
            "Paper (6ND estimate for π0, per-sample passes for CoVer):",
            "",
            rp.markdown_table(["run", "total FLOPs", "relative"], paper_rows),
        ]
        sections.append(("Training compute", "\n".join(body)))
    path = rp.write_report(out, sections)
    m["report"] = str(path)
    save_manifest(state)
    hooks.done("report", str(path))
