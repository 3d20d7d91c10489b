"""The README's main job: both experiments of the paper, each with its report, and a combined summary.

    scripts/dev.sh experiment [--out DIR] [--duration S]

Runs ``simulate`` for the line and the ellipse scenarios into ``DIR/line`` and ``DIR/ellipse`` (default
``out/``) and writes ``DIR/summary.md`` with both runs' figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dual_space_controller import simulate


def main(argv: list[str] | None = None) -> int:
    """Run both scenarios; exit non-zero if either fails."""
    ap = argparse.ArgumentParser(prog='experiment (main job)')
    ap.add_argument('--out', default='out', help='output directory (default: out)')
    ap.add_argument('--duration', type=float, default=None, help='simulated seconds per run')
    args = ap.parse_args(argv)
    out = Path(args.out)
    rows = []
    for scenario in ('line', 'ellipse'):
        extra = ['--duration', str(args.duration)] if args.duration else []
        rc = simulate.main(['--scenario', scenario, '--out', str(out / scenario), *extra])
        if rc != 0:
            return rc
        rows.append((scenario, json.loads((out / scenario / 'metrics.json').read_text())))
    lines = ['# Reach then see: offline experiments', '',
             '| scenario | t_v (s) | t_r (s) | image error RMS last 2 s (V) | max last 2 s (V) | peak torque (N m) '
             '| largest torque jump (N m) | largest V rise | steps/s |', '|---|---|---|---|---|---|---|---|---|']
    for name, m in rows:
        lines.append(f"| {name} | {m['t_v']} | {m['t_r']} | {m['image_error_rms_last_2s']:.3e} | "
                     f"{m['image_error_max_last_2s']:.3e} | {[round(x, 3) for x in m['tau_peak']]} | "
                     f"{m['tau_jump_max']:.3f} | {m['v_max_rise']:.2e} | {m['steps_per_second']:.0f} |")
    (out / 'summary.md').write_text('\n'.join(lines) + '\n')
    print('\n'.join(lines))
    return 0


if __name__ == '__main__':
    sys.exit(main())
