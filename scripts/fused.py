"""Replays a fused descriptor (issue 13) from two encoders' `eval --predictions` (see scripts/fused.sh).

    python3 scripts/fused.py SET_DIR A_GALLERY B_GALLERY [WEIGHT...]

A panorama's fused score is (s_A + w * s_B) / (1 + w), where s_X is its best-window cosine in
gallery X: the score-level (late) fusion of two galleries of the same panoramas. Concatenating the
two L2-normalised descriptors, B scaled by sqrt(w), gives the same score per window; per panorama
the two maxima may come from different windows, so each panorama's score is at least what one
fused window descriptor would give it (late fusion: each encoder picks its own best window).

scripts/fused.sh keeps every panorama's score (`eval --exact --predictions-top 100000`). Given
shorter lists, a panorama missing from one gets that list's last score (a bound from above), and
the replay prints how often a fused top 10 held such a bound (0 % with full lists).
Panoramas are matched across galleries by external id.

    python3 scripts/fused.py SET_DIR A_GALLERY B_GALLERY [WEIGHT...] --rerank

also replays the default re-ranking over the fused order: the top 20 by fused score re-ordered by
fused score + the local-match bonus (`rank_score - score`) that `eval --rerank 100` gave each of A's
top 100 (A_GALLERY.rerank100.PROTOCOL.jsonl). A fused top 20 that leaves A's top 100 gets no bonus;
the replay counts those. With weight 0 it reproduces A's own re-ranked recall.
"""

import csv
import json
import sys

RECALL_AT = (1, 5, 10)


def key_of(answer):
    return answer["external_id"] or answer["panorama_id"]


def best_scores(answers):
    """external id -> (score, positive), and the list's floor (its last score)."""
    scores = {}
    for a in answers:
        scores[key_of(a)] = (a["score"], a["positive"])
    floor = min((s for s, _ in scores.values()), default=0.0)
    return scores, floor


def fused_order(a_answers, b_answers, weight):
    """(fused score, positive, key, missing a term) for every panorama in either list, best first;
    a panorama missing from a non-empty list gets that list's floor."""
    a, a_floor = best_scores(a_answers)
    b, b_floor = best_scores(b_answers)
    fused = []
    for key in set(a) | set(b):
        sa, pa = a.get(key, (a_floor, False))
        sb, pb = b.get(key, (b_floor, False))
        missing = key not in a or (bool(b) and key not in b)
        fused.append(((sa + weight * sb) / (1 + weight), pa or pb, key, missing))
    fused.sort(key=lambda v: -v[0])
    return fused


def fused_ranking(a_answers, b_answers, weight):
    fused = fused_order(a_answers, b_answers, weight)
    bounded = sum(1 for *_, missing in fused[: max(RECALL_AT)] if missing)
    return [positive for _, positive, _, _ in fused], bounded


RERANK_K = 20


def reranked(a_answers, b_answers, bonus_answers, weight):
    """The fused order with its top RERANK_K re-ordered by fused score + A's local-match bonus;
    and how many of that top had no bonus on record."""
    fused = fused_order(a_answers, b_answers, weight)
    bonus = {key_of(x): x["rank_score"] - x["score"] for x in bonus_answers}
    head, tail = fused[:RERANK_K], fused[RERANK_K:]
    unknown = sum(1 for _, _, key, _ in head if key not in bonus)
    head.sort(key=lambda v: -(v[0] + bonus.get(v[2], 0.0)))
    return [positive for _, positive, _, _ in head + tail], unknown


def recall(rankings):
    n = max(len(rankings), 1)
    return [100.0 * sum(any(r[:k]) for r in rankings) / n for k in RECALL_AT]


def main():
    args = [a for a in sys.argv[1:] if a != "--rerank"]
    with_rerank = len(args) < len(sys.argv) - 1
    set_dir, a_gallery, b_gallery = args[:3]
    weights = [float(w) for w in args[3:]] or [0.0, 0.25, 0.5, 1.0, 2.0]
    if with_rerank:
        return replay_rerank(set_dir, a_gallery, b_gallery, weights)
    protocols = ("synthetic", "hard", "neighbour")
    print("| B weight | " + " | ".join(f"{p} R@1 / 5 / 10" for p in protocols) + " | bounded answers in a top 10 |")
    print("|---|---|---|---|---|")
    per_protocol = {}
    for protocol in protocols:
        queries = list(csv.DictReader(open(f"{set_dir}/q_{protocol}/queries.csv")))
        outcomes = []
        for gallery in (a_gallery, b_gallery):
            lines = [json.loads(line) for line in open(f"{gallery}.all.{protocol}.jsonl")]
            assert len(lines) == len(queries), f"{gallery}: {len(lines)} outcomes, {len(queries)} queries"
            outcomes.append([o["answers"] for o in lines])
        per_protocol[protocol] = outcomes
    for weight in weights + ["B alone"]:
        cells, bounded_total, answers_total = [], 0, 0
        for protocol in protocols:
            a_lists, b_lists = per_protocol[protocol]
            rankings = []
            for a_answers, b_answers in zip(a_lists, b_lists):
                if weight == "B alone":
                    ranking, bounded = fused_ranking(b_answers, [], 0.0)
                else:
                    ranking, bounded = fused_ranking(a_answers, b_answers, weight)
                rankings.append(ranking)
                bounded_total += bounded
                answers_total += max(RECALL_AT)
            cells.append(" / ".join(f"{v:.1f}" for v in recall(rankings)))
        share = 100.0 * bounded_total / max(answers_total, 1)
        print(f"| {weight} | " + " | ".join(cells) + f" | {share:.1f} % |")


def replay_rerank(set_dir, a_gallery, b_gallery, weights):
    protocols = ("synthetic", "hard", "neighbour")
    print("| B weight, re-ranked K = 20 | " + " | ".join(f"{p} R@1 / 5 / 10" for p in protocols) + " | top 20 without a bonus |")
    print("|---|---|---|---|---|")
    loaded = {}
    for protocol in protocols:
        files = (f"{a_gallery}.all.{protocol}.jsonl", f"{b_gallery}.all.{protocol}.jsonl",
                 f"{a_gallery}.rerank100.{protocol}.jsonl")
        loaded[protocol] = [[json.loads(line)["answers"] for line in open(f)] for f in files]
        assert len({len(x) for x in loaded[protocol]}) == 1, f"{protocol}: outcome counts differ"
    for weight in weights:
        cells, unknown, total = [], 0, 0
        for protocol in protocols:
            rankings = []
            for a_answers, b_answers, bonus_answers in zip(*loaded[protocol]):
                ranking, missing = reranked(a_answers, b_answers, bonus_answers, weight)
                rankings.append(ranking)
                unknown += missing
                total += RERANK_K
            cells.append(" / ".join(f"{v:.1f}" for v in recall(rankings)))
        print(f"| {weight} | " + " | ".join(cells) + f" | {100.0 * unknown / max(total, 1):.1f} % |")


if __name__ == "__main__":
    main()
