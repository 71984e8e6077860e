"""``envsim`` command line: the paper's reproductions as tables (or ``--json``)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict

from envsim import EnvsimError
from envsim.constants import CONSTANT_SETS
from envsim.integrators import INTEGRATORS


def _number(text: str, kind: type[float] | type[int]) -> float | int:
    """``text`` as a number of ``kind``, else argparse's usage error."""
    try:
        return kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def positive(kind: type[float] | type[int]):  # type: ignore[no-untyped-def]
    """An argparse ``type``: a number of ``kind`` above 0, else a usage error (status 2)."""
    def parse(text: str) -> float | int:
        value = _number(text, kind)
        if value <= 0:
            raise argparse.ArgumentTypeError(f"expected a value > 0, got {text}")
        return value

    return parse


def within(lo: float, hi: float, unit: str = "",  # type: ignore[no-untyped-def]
           kind: type[float] | type[int] = float):
    """An argparse ``type``: a number of ``kind`` in [lo, hi], else a usage error (status
    2)."""
    def parse(text: str) -> float | int:
        value = _number(text, kind)
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"expected {lo:g} … {hi:g}{unit}, got {text}")
        return value

    return parse


def positive_list(kind: type[float] | type[int]):  # type: ignore[no-untyped-def]
    """An argparse ``type``: comma-separated numbers of ``kind``, each above 0."""
    one = positive(kind)

    def parse(text: str) -> list[float | int]:
        return [one(x.strip()) for x in text.split(",")]

    return parse


def _fmt(x: float | None, spec: str = ".4e") -> str:
    return "—" if x is None else format(x, spec)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def cmd_table1(args: argparse.Namespace) -> int:
    from envsim.reproductions import table1

    rows = table1(r_au=args.au, integrator=args.integrator, constants=args.constants)
    if args.json:
        print(
            json.dumps(
                [
                    {
                        "n": r.n,
                        "dv_m_s": r.dv_m_s,
                        "dr_m": r.dr_m,
                        "paper_dv_m_s": r.paper_dv_m_s,
                        "paper_dr_m": r.paper_dr_m,
                        "rel_diff_dv": r.rel_diff_dv,
                        "rel_diff_dr": r.rel_diff_dr,
                    }
                    for r in rows
                ],
                indent=1,
            )
        )
        return 0
    print(f"Table 1 at {args.au} AU, {args.integrator}, dt = 1 s, constants {args.constants!r}")
    print(
        _table(
            [
                "n (s)",
                "speed − v0 (m/s)",
                "radius − r0 (m)",
                "paper Δv",
                "paper Δr",
                "rel diff Δv",
                "rel diff Δr",
            ],
            [
                [
                    str(r.n),
                    _fmt(r.dv_m_s),
                    _fmt(r.dr_m),
                    _fmt(r.paper_dv_m_s),
                    _fmt(r.paper_dr_m),
                    _fmt(r.rel_diff_dv, "+.1e"),
                    _fmt(r.rel_diff_dr, "+.1e"),
                ]
                for r in rows
            ],
        )
    )
    return 0


def cmd_lightforce(args: argparse.Namespace) -> int:
    from envsim.reproductions import lightforce_table

    rows, best = lightforce_table(r_au=args.au, step_deg=args.step, constants=args.constants)
    if args.json:
        print(
            json.dumps(
                {"r_au": args.au, "rows": [asdict(r) for r in rows], "max_lift": asdict(best)},
                indent=1,
            )
        )
        return 0
    print(f"Light force on the paper's sail (1 kg, 100 m², f_r = 1) at {args.au} AU")
    print(
        _table(
            ["θ (deg)", "drag (m/s²)", "lift (m/s²)"],
            [[f"{r.theta_deg:.1f}", _fmt(r.drag_m_s2), _fmt(r.lift_m_s2)] for r in rows],
        )
    )
    print(
        f"maximum lift {best.lift_m_s2:.4e} m/s² at θ = {best.theta_deg:.2f}° "
        f"(drag there {best.drag_m_s2:.4e} m/s²)"
    )
    return 0


def cmd_race(args: argparse.Namespace) -> int:
    from envsim.reproductions import race

    rows = race(
        theta_deg=args.theta,
        r_au=args.au,
        days=args.days,
        t0_s=args.t0,
        integrator=args.integrator,
        constants=args.constants,
    )
    if args.json:
        print(json.dumps([asdict(r) for r in rows], indent=1))
        return 0
    print(
        f"Sail holding θ = {args.theta}° against a ball, both from the circular orbit at "
        f"{args.au} AU (from t0 = {args.t0} s)"
    )
    print(
        _table(
            ["t (days)", "along-track (m)", "radial (m)", "speed diff (m/s)"],
            [
                [
                    f"{r.t_s / 86400:.2f}",
                    _fmt(r.along_track_m),
                    _fmt(r.radial_m),
                    _fmt(r.speed_diff_m_s),
                ]
                for r in rows
            ],
        )
    )
    last = rows[-1]
    verdict = "behind" if last.along_track_m < 0 else "ahead of"
    print(
        f"after {last.t_s / 86400:.2f} days the sail is {abs(last.along_track_m):.4e} m "
        f"{verdict} the ball"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``envsim`` argument parser."""
    p = argparse.ArgumentParser(prog="envsim", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def common(sp: argparse.ArgumentParser, integrator: bool = True) -> None:
        sp.add_argument(
            "--au",
            type=positive(float),
            default=1.0,
            metavar="R",
            help="orbit radius in AU (default 1)",
        )
        sp.add_argument("--constants", choices=sorted(CONSTANT_SETS), default="paper")
        if integrator:
            sp.add_argument("--integrator", choices=INTEGRATORS, default="symplectic-euler")
        sp.add_argument("--json", action="store_true", help="print JSON instead of a table")

    t1 = sub.add_parser("table1", help="the paper's Table 1 (orbit accuracy over a year)")
    common(t1)
    t1.set_defaults(func=cmd_table1)
    lf = sub.add_parser("lightforce", help="drag and lift against θ, eqs. (4)–(5)")
    common(lf, integrator=False)
    lf.add_argument(
        "--step",
        type=positive(float),
        default=5.0,
        metavar="DEG",
        help="θ step in degrees (default 5)",
    )
    lf.set_defaults(func=cmd_lightforce)
    rc = sub.add_parser("race", help="the paper's Fig. 4: a sail holding θ against a ball")
    common(rc)
    rc.add_argument(
        "--theta",
        type=within(-90.0, 90.0, " degrees (90 is edge-on)"),
        required=True,
        metavar="DEG",
        help="θ the sail holds, degrees, −90 … 90 (−35.3 slows it, +35.3 speeds it)",
    )
    rc.add_argument("--days", type=positive(float), default=30.0, metavar="D")
    rc.add_argument(
        "--t0",
        type=within(0, 10**10, " s", kind=int),
        default=0,
        metavar="S",
        help="seconds flown edge-on before the sail turns to θ (default 0)",
    )
    rc.set_defaults(func=cmd_race)
    return p


def pipe_safe(main: Callable[[], int]) -> int:
    """Run a command's ``main``; when the reader of its output goes away (``envsim table1
    | head -1``), end quietly with status 1, Python's own for it, not with a traceback."""
    try:
        status = main()
        sys.stdout.flush()  # what is still buffered fails here, inside the try
        return status
    except BrokenPipeError:
        # The interpreter flushes stdout once more on its way out: let that go nowhere.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``envsim`` console script."""
    return pipe_safe(lambda: _main(argv))


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (EnvsimError, ValueError) as exc:
        print(f"envsim {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
