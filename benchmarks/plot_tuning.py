"""Best-so-far loss against world-rollouts for the methods of ``benchmarks/tuning.py`` results.

Issue 8's target reads off this figure: the gradient reaches CMA-ES's best loss (the dashed
horizontal line) left of the dotted vertical line, a tenth of the world-rollouts CMA-ES needed
to get there. Each input is a results file of ``benchmarks/tuning.py`` or a collection of them
(a JSON object whose values are such results, as the raw files in ``benchmarks/results``
that hold several runs); ``FILE:KEY`` picks one result of a collection (``FILE:A.B`` one
nested deeper, as ``damped.comparison``), ``=LABEL`` after
either names its curve. The gradient-free methods are drawn once, from the first input that holds
them; every input's gradient is drawn, labelled by its key (or the label given).

    python benchmarks/plot_tuning.py \\
        benchmarks/results/tuning_learning_rate_decay_cpu_2026-12-24.json:ch5_lr_0.2_to_0.02 \\
        benchmarks/results/tuning_learning_rate_decay_cpu_2026-12-24.json:ch5_lr_0.3_constant \\
        --out runs/ch5_curves.png --title "chapter 5, 1 world x 1 s"
"""

from __future__ import annotations

import argparse
import json

import numpy as np

BASELINES = ("cma_es", "random_search")


def _is_result(d) -> bool:
    return isinstance(d, dict) and isinstance(d.get("methods"), dict) and "worlds" in d


def load_inputs(specs: list[str]) -> list[tuple[str, dict]]:
    """``[(label, result), ...]`` from ``FILE[:KEY][=LABEL]`` specs; a
    collection without a key gives all its results, labelled by their keys. Errors name the
    file and list the keys there."""
    out = []
    for spec in specs:
        spec, _, label = spec.partition("=")
        path, _, key = spec.partition(":")
        with open(path) as f:
            d = json.load(f)
        if _is_result(d):
            if key:
                raise SystemExit(f"{path} is one result: it has no key {key!r}")
            out.append((label or path.rsplit("/", 1)[-1].removesuffix(".json"), d))
            continue
        if key and "." in key and not (isinstance(d, dict) and key in d):
            # a dotted path into nested collections (damped.comparison); a key that holds a
            # dot itself (seed1_lr0.5) is taken as it is
            node = d
            for part in key.split("."):
                if not isinstance(node, dict) or part not in node:
                    raise SystemExit(f"{path}: no {part!r} on the path {key!r}")
                node = node[part]
            if not _is_result(node):
                raise SystemExit(f"{path}: {key!r} is not a tuning.py result")
            out.append((label or key, node))
            continue
        found = {k: v for k, v in d.items() if _is_result(v)} if isinstance(d, dict) else {}
        if not found:
            raise SystemExit(f"{path}: neither a tuning.py result nor a collection of them")
        if key:
            if key not in found:
                raise SystemExit(f"{path}: no result {key!r}; valid: {', '.join(found)}")
            out.append((label or key, found[key]))
        else:
            out.extend(found.items())
    return out


def curves(inputs: list[tuple[str, dict]]) -> dict:
    """The curves to draw: ``{name: (world_rollouts, best_so_far)}``, the baselines once (from
    the first input holding each) and the gradient of every input, and ``target``: CMA-ES's
    best loss with a tenth of the world-rollouts it took to first reach it (None without
    CMA-ES)."""
    out, target = {}, None
    for label, res in inputs:
        for m, rec in res["methods"].items():
            if not rec.get("losses"):
                continue
            x = np.asarray(rec["evaluations"], float)  # tuning.py counts world-rollouts
            y = np.minimum.accumulate(np.asarray(rec["losses"], float))
            if m in BASELINES:
                if m in out:
                    continue
                out[m] = (x, y)
                if m == "cma_es":
                    first = x[int(np.argmax(y <= y[-1]))]
                    target = {"loss": float(y[-1]), "rollouts": float(first),
                              "tenth": float(first) / 10.0}
            else:
                name = label if m == "gradient" else f"{label} ({m})"
                out[name] = (x, y)
    return {"curves": out, "target": target}


def plot(data: dict, path: str, title: str | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for name, (x, y) in data["curves"].items():
        style = {"color": "k", "lw": 2.0} if name == "cma_es" else (
            {"color": "0.6", "lw": 1.5} if name == "random_search" else {"lw": 1.2})
        ax.step(x, y, where="post", label=name.replace("_", " "), **style)
    t = data["target"]
    if t is not None:
        ax.axhline(t["loss"], color="k", ls="--", lw=0.8)
        ax.axvline(t["tenth"], color="k", ls=":", lw=0.8)
        ax.annotate("a tenth of CMA-ES's rollouts to its best", (t["tenth"], t["loss"]),
                    xytext=(4, 30), textcoords="offset points", fontsize=8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("world-rollouts")
    ax.set_ylabel("best loss so far")
    if title:
        ax.set_title(title)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("inputs", nargs="+", help="FILE[:KEY][=LABEL]")
    ap.add_argument("--out", required=True, help="the figure (.png)")
    ap.add_argument("--title")
    args = ap.parse_args(argv)
    data = curves(load_inputs(args.inputs))
    plot(data, args.out, args.title)
    print(f"{'curve':40s} {'best':>10s} {'rollouts':>10s}")
    for name, (x, y) in data["curves"].items():
        print(f"{name:40s} {y[-1]:10.4g} {x[-1]:10.0f}")
    t = data["target"]
    if t is not None:
        print(f"target: {t['loss']:.4g} within {t['tenth']:.0f} world-rollouts "
              f"(CMA-ES first reached it after {t['rollouts']:.0f})")
    print("wrote", args.out)


if __name__ == "__main__":
    main()
