"""k-means curation of a rephrase bank (paper appendix "Verifier Scaling Details": 128 rephrases per
instruction are embedded and clustered with k-means to curate the 8x/16x/32x/64x subsets).

The paper embeds with Qwen3-Embedding; the default here is the packaged MiniLM sentence encoder, and any
callable `list[str] -> (n, d)` can be plugged in.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np

Embedder = Callable[[list[str]], np.ndarray]  # n texts -> (n, d) float array


def select_by_kmeans(embeddings: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """Indices of k distinct rows, one per k-means cluster: the member closest to each centroid.

    embeddings (n, d) -> (k,) int64, ordered by cluster size (largest first) so a prefix stays representative.
    """
    from sklearn.cluster import KMeans

    n = len(embeddings)
    if k > n:
        raise ValueError(f"cannot select {k} of only {n} rephrases")
    if k == n:
        return np.arange(n)
    km = KMeans(n_clusters=k, n_init=4, random_state=seed).fit(embeddings)
    dist = np.linalg.norm(embeddings[:, None, :] - km.cluster_centers_[None, :, :], axis=-1)  # (n, k)
    sizes = np.bincount(km.labels_, minlength=k)
    chosen: list[int] = []
    taken = np.zeros(n, dtype=bool)
    for c in np.argsort(-sizes, kind="stable"):
        # prefer a member of the cluster; an empty cluster (duplicate points) takes the nearest free row
        order = np.argsort(dist[:, c] + np.where(km.labels_ == c, 0.0, 1e6))
        pick = next(i for i in order if not taken[i])
        taken[pick] = True
        chosen.append(int(pick))
    return np.asarray(chosen, dtype=np.int64)


def curate(
    bank: Mapping[str, Sequence[str]],
    sizes: Sequence[int] = (8, 16, 32, 64),
    embedder: Embedder | None = None,
    seed: int = 0,
) -> dict[int, dict[str, list[str]]]:
    """{size: {template: size rephrases}} chosen by k-means over text embeddings of each template's bank."""
    embed = embedder or minilm_embedder()
    out: dict[int, dict[str, list[str]]] = {int(s): {} for s in sizes}
    for template, rephrases in bank.items():
        texts = list(dict.fromkeys(rephrases))
        if max(sizes) > len(texts):
            raise ValueError(
                f"{template!r} has only {len(texts)} distinct rephrases, fewer than the largest size {max(sizes)}; "
                "build a larger bank (--n) or ask for smaller sizes"
            )
        emb = np.asarray(embed(texts), dtype=np.float64)
        if emb.shape[0] != len(texts):
            raise ValueError(f"embedder returned {emb.shape[0]} rows for {len(texts)} texts")
        for size in sizes:
            out[int(size)][template] = [texts[i] for i in select_by_kmeans(emb, int(size), seed)]
    return out


def minilm_embedder(path: str | None = None, batch_size: int = 64) -> Embedder:
    """Mean-pooled, L2-normalised MiniLM sentence embeddings (the all-MiniLM-L6-v2 recipe), on CPU."""
    import torch

    from cover.backbones.minilm import MiniLMText

    tower = MiniLMText(path, max_tokens=64).eval()

    @torch.no_grad()
    def embed(texts: list[str]) -> np.ndarray:
        rows = []
        for i in range(0, len(texts), batch_size):
            tokens, mask = tower.encode_texts(list(texts[i : i + batch_size]))  # (B, L, D), (B, L)
            m = mask.unsqueeze(-1).float()
            pooled = (tokens * m).sum(1) / m.sum(1).clamp(min=1.0)
            rows.append(torch.nn.functional.normalize(pooled, dim=-1).numpy())
        return np.concatenate(rows)

    return embed
