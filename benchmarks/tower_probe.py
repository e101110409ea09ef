"""Does the frozen image tower tell same-kind objects apart? A linear probe of its patch tokens, per object.

The verifier can only follow "put redbull can on plate" rather than "put coke can on plate" if the image tokens
it attends over say which can is where. This fits a fresh linear localisation head (`LocalisationHead`: a
LayerNorm and one linear layer over the frozen tokens, the tower's own pretraining loss) on 80 % of a dataset's
episodes and, on the other 20 %, reports per object of the catalogue:
  error     mean image-plane distance (units of half the image) of its predicted position from the truth;
  confused  in frames that also hold an object of its category (the Coke can beside the Red Bull can), the
            share whose predicted position is nearer that other object than the object itself.
Pass `random` as a tower for the seeded random conv net, the embedded backbone without pretraining.

    .venv/bin/python benchmarks/tower_probe.py --data fresh_training_mix --tower artifacts/demo/tower random
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def probe(tower: str, data, rows: np.ndarray, is_val: np.ndarray, steps: int, image_size: int) -> dict[str, dict]:
    """Fit the probe on rows[~is_val], report per object on rows[is_val]."""
    from cover.backbones.convnet import PatchConvNet
    from cover.backbones.tower import (
        LocalisationHead,
        frame_pixels,
        load_tower_state,
        localisation_loss,
        object_labels,
        patch_centres,
    )
    from cover.sim.objects import OBJECTS

    torch.manual_seed(0)
    net = PatchConvNet(image_size, 128)
    if tower != "random":
        net.load_state_dict(load_tower_state(tower, image_size, 128)[0])
    net.eval()
    labels = torch.from_numpy(object_labels(data.objects[rows]))
    with torch.no_grad():
        feats = torch.cat([net(frame_pixels(data.images[rows[i : i + 256]], image_size)) for i in range(0, len(rows), 256)])
    fit, test = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    head = LocalisationHead(feats.shape[-1], labels.shape[1])
    opt = torch.optim.AdamW(head.parameters(), lr=3e-3, weight_decay=0.01)
    centres = patch_centres(net.grid)
    draw = np.random.default_rng(1)
    for _ in range(steps):
        b = fit[draw.integers(0, len(fit), 128)]
        loss, _ = localisation_loss(head(feats[b]), labels[b], centres, 0.6 * 2 / net.grid, 4.0, 0.5)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        expected = torch.einsum("bpo,pc->boc", head(feats[test]).softmax(1), centres).numpy()
    lab = labels[test].numpy()
    names = list(OBJECTS)
    out = {}
    for o, name in enumerate(names):
        if OBJECTS[name].kind != "object":
            continue
        present = lab[:, o, 0] > 0.5
        error = np.linalg.norm(expected[:, o] - lab[:, o, 1:3], axis=1)
        both = np.zeros(len(lab), bool)
        nearer = np.zeros(len(lab), bool)
        for s, other in enumerate(names):
            if other == name or OBJECTS[other].kind != "object" or OBJECTS[other].category != OBJECTS[name].category:
                continue
            with_other = present & (lab[:, s, 0] > 0.5)
            nearer |= with_other & (np.linalg.norm(expected[:, o] - lab[:, s, 1:3], axis=1) < error)
            both |= with_other
        out[name] = {"frames": int(present.sum()), "error": float(error[present].mean()) if present.any() else None,
                     "with_same_kind": int(both.sum()), "confused": float(nearer[both].mean()) if both.any() else None}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="a LeRobot dataset with scene labels (cover data generate)")
    ap.add_argument("--tower", nargs="+", default=["artifacts/demo/tower"], help="tower folders, or 'random'")
    ap.add_argument("--frames", type=int, default=10_000, help="frames drawn from the dataset")
    ap.add_argument("--steps", type=int, default=1500, help="probe optimizer steps (batch 128)")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from cover.data.lerobot import load_windows

    data = load_windows(args.data)
    if data.objects is None:
        raise SystemExit(f"{args.data} has no scene labels: generate it with `cover data generate --scene-labels`")
    rng = np.random.default_rng(0)
    rows = np.sort(rng.choice(len(data), size=min(args.frames, len(data)), replace=False))
    episodes = np.unique(data.episode)
    is_val = np.isin(data.episode[rows], rng.choice(episodes, size=max(1, len(episodes) // 5), replace=False))
    results = {t: probe(t, data, rows, is_val, args.steps, args.image_size) for t in args.tower}
    print(f"{int((~is_val).sum())} probe-fit frames, {int(is_val.sum())} held-out frames; error in half-image units")
    print("| object | frames | " + " | ".join(f"{t}: error / confused (frames)" for t in args.tower) + " |")
    print("|---|---|" + "---|" * len(args.tower))
    first = results[args.tower[0]]
    for name in first:
        cells = []
        for t in args.tower:
            r = results[t][name]
            err = "–" if r["error"] is None else f"{r['error']:.3f}"
            conf = "–" if r["confused"] is None else f"{100 * r['confused']:.0f} %"
            cells.append(f"{err} / {conf} ({r['with_same_kind']})")
        print(f"| {name} | {first[name]['frames']} | " + " | ".join(cells) + " |")
    for t in args.tower:
        rs = [r for r in results[t].values() if r["error"] is not None]
        w = sum(r["frames"] for r in rs)
        cw = sum(r["with_same_kind"] for r in rs if r["confused"] is not None)
        err = sum(r["error"] * r["frames"] for r in rs) / w
        conf = sum(r["confused"] * r["with_same_kind"] for r in rs if r["confused"] is not None) / max(1, cw)
        print(f"{t}: mean error {err:.3f}, nearer a same-kind object in {100 * conf:.1f} % of {cw} frames")


if __name__ == "__main__":
    main()
