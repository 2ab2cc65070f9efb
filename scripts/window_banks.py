"""Replays window banks from per-bank `eval --predictions` (see scripts/window_banks.sh).

    python3 scripts/window_banks.py SET_DIR BANK=GALLERY...

For each protocol's query set in SET_DIR (q_synthetic, q_hard, q_neighbour) and each bank (a
gallery of the same panoramas with other windows), reads GALLERY.PROTOCOL.jsonl and prints R@1/5/10:
- each bank alone;
- "all banks": a panorama scores as its best window over every bank (max cosine), as one gallery
  holding every bank's windows would rank it;
- "by FoV": only the bank whose FoV is nearest the FoV the encoder sees (the square centre crop of
  the photo, from its horizontal FoV and size, as a phone's EXIF focal length gives it);
- "by FoV + 60": that bank and the 60° one together (max cosine).
Panoramas are matched across galleries by external id (each gallery numbers its own).
"""

import csv
import json
import math
import sys

RECALL_AT = (1, 5, 10)


def crop_fov(hfov_deg, width, height):
    """FoV of the square centre crop of a photo of `hfov_deg` horizontally: the crop spans the
    short side, so a landscape photo's crop is narrower than its horizontal FoV."""
    half = math.radians(hfov_deg) / 2
    return math.degrees(2 * math.atan(math.tan(half) * min(width, height) / width))


def ranked(answer_lists):
    """Merges answer lists into one ranking by each panorama's best score."""
    best = {}
    for answers in answer_lists:
        for a in answers:
            key = a["external_id"] or a["panorama_id"]
            if key not in best or a["score"] > best[key][0]:
                best[key] = (a["score"], a["positive"])
            elif a["positive"]:
                best[key] = (best[key][0], True)
    return [positive for _, positive in sorted(best.values(), key=lambda v: -v[0])]


def recall(rankings):
    n = max(len(rankings), 1)
    return [100.0 * sum(any(r[:k]) for r in rankings) / n for k in RECALL_AT]


def main():
    set_dir, pairs = sys.argv[1], sys.argv[2:]
    banks = [(p.split("=", 1)[0], p.split("=", 1)[1]) for p in pairs]
    fov_of = {name: float(name.split(":")[0]) for name, _ in banks}
    print("| windows | " + " | ".join(f"{p} R@1 / 5 / 10" for p in ("synthetic", "hard", "neighbour")) + " |")
    print("|---|---|---|---|")
    rows = {}
    for protocol in ("synthetic", "hard", "neighbour"):
        queries = list(csv.DictReader(open(f"{set_dir}/q_{protocol}/queries.csv")))
        per_bank = {}
        for name, gallery in banks:
            outcomes = [json.loads(line) for line in open(f"{gallery}.{protocol}.jsonl")]
            assert len(outcomes) == len(queries), f"{gallery}: {len(outcomes)} outcomes, {len(queries)} queries"
            per_bank[name] = [o["answers"] for o in outcomes]
        fovs = [crop_fov(float(q["hfov_deg"]), int(q["width"]), int(q["height"])) for q in queries]
        nearest = [min(fov_of, key=lambda b: abs(fov_of[b] - f)) for f in fovs]
        results = {}
        for name in per_bank:
            results[f"bank {name}"] = recall([ranked([a]) for a in per_bank[name]])
        n = len(queries)
        results["all banks (max cosine)"] = recall([ranked([per_bank[b][i] for b in per_bank]) for i in range(n)])
        results["by FoV (nearest bank)"] = recall([ranked([per_bank[nearest[i]][i]]) for i in range(n)])
        with_60 = [b for b in per_bank if fov_of[b] == 60.0 and ":" not in b]
        if with_60:
            results["by FoV + 60"] = recall(
                [ranked([per_bank[nearest[i]][i]] + [per_bank[with_60[0]][i]]) for i in range(n)]
            )
        for row, r in results.items():
            rows.setdefault(row, []).append(" / ".join(f"{v:.1f}" for v in r))
    for row, cells in rows.items():
        print(f"| {row} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
