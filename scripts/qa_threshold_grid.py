#!/usr/bin/env python3
"""Grid search of the QA flag's thresholds over `eval` results (tuning cohorts only).

Usage: scripts/qa_threshold_grid.py FAMILY=results.csv [FAMILY=results.csv ...]
e.g.   scripts/qa_threshold_grid.py clinical=t_c4300/results.csv basic=t_b3/results.csv

Replays `pipeline::qa::verdict` from the `qa_*` columns of the BCPD++ rows (a
case is wrong when its correspondence error is > 5 mm) and prints the default
thresholds' counts, then the settings with the highest recall whose worst
per-family false-flag rate is lowest. Never run it on an evaluation cohort.
"""
import csv
import itertools
import math
import sys

WRONG_MM = 5.0
DEFAULT = dict(surface=3.0, landmark=12.0, coarse_fine=6.0, off_peak_deg=20.0,
               off_peak_gain=0.5, margin=-0.2, signal=0.001, lv=0.2)
GRID = dict(surface=[2.5, 3.0, 3.5], landmark=[12.0], coarse_fine=[4.0, 5.0, 6.0, 8.0],
            off_peak_deg=[20.0, 30.0, 45.0], off_peak_gain=[0.3, 0.5, 0.8],
            margin=[-0.5, -0.3, -0.2, -0.1, 0.0], signal=[0.0, 0.0005, 0.001, 0.002],
            lv=[0.0, 0.1, 0.15, 0.2])


def number(row, key):
    v = row.get(key, '')
    return float(v) if v not in ('', None) else math.nan


def cases(arguments):
    out = []
    for arg in arguments:
        family, path = arg.split('=', 1)
        for r in csv.DictReader(open(path)):
            if r['method'] != 'bcpd++' or r['error']:
                continue
            out.append(dict(family=family, wrong=number(r, 'mpe_correspondence_mm') > WRONG_MM,
                            surface=number(r, 'qa_surface_mm'), landmark=number(r, 'qa_landmark_mm'),
                            coarse_fine=number(r, 'qa_coarse_fine_mm'), best=number(r, 'qa_roll_best_deg'),
                            gain=number(r, 'qa_roll_gain'), margin=number(r, 'qa_roll_margin'),
                            lv=number(r, 'qa_lv_agreement'), signal=number(r, 'qa_roll_signal')))
    return out


def flagged(c, t):
    # as qa::verdict: a NaN signal is not a pass
    over = lambda v, limit: math.isnan(v) or v > limit
    if over(c['surface'], t['surface']) or over(c['landmark'], t['landmark']) \
            or over(c['coarse_fine'], t['coarse_fine']):
        return True
    if math.isnan(c['best']):
        return True  # no roll profile: qa_incomplete
    if abs(c['best']) >= t['off_peak_deg'] and c['gain'] > t['off_peak_gain']:
        return True
    signal = 0.0 if math.isnan(c['signal']) else c['signal']
    if c['margin'] < t['margin'] or signal < t['signal']:
        return True
    return not c['lv'] >= t['lv']


def counts(all_cases, t):
    out = {}
    for family in sorted({c['family'] for c in all_cases}):
        fam = [c for c in all_cases if c['family'] == family]
        wrong = [c for c in fam if c['wrong']]
        right = [c for c in fam if not c['wrong']]
        out[family] = (sum(flagged(c, t) for c in wrong), len(wrong),
                       sum(flagged(c, t) for c in right), len(right))
    return out


def main():
    all_cases = cases(sys.argv[1:])
    print('default', counts(all_cases, DEFAULT), '(flagged wrong, wrong, flagged right, right)')
    results = []
    for values in itertools.product(*GRID.values()):
        t = dict(zip(GRID.keys(), values))
        k = counts(all_cases, t)
        recall = sum(v[0] for v in k.values()) / max(1, sum(v[1] for v in k.values()))
        worst_false = max(v[2] / max(1, v[3]) for v in k.values())
        results.append((recall, -worst_false, t, k))
    # the frontier: for each recall reached, the lowest worst per-family false-flag rate
    best = {}
    for recall, neg_false, t, k in results:
        if recall not in best or -neg_false < -best[recall][1]:
            best[recall] = (recall, neg_false, t, k)
    for recall in sorted(best, reverse=True)[:6]:
        _, neg_false, t, k = best[recall]
        print(f'recall {recall:.3f} worst false-flag rate {-neg_false:.2f}', t, k)

if __name__ == '__main__':
    main()
