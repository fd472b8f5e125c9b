"""IPOPT (exact derivatives, casadi) as a second reference for the D-MPC problem, the
RTI setting, and their benchmarks. Skipped where the optional bench extra is missing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fleet_agents.control.params import MpcSettings
from orchestrator.bench.instances import random_instances
from orchestrator.bench.reference_solver import reference_cost, solve_reference
from orchestrator.cli import main

pytest.importorskip("casadi", reason="the bench extra (casadi) is not installed")

from orchestrator.bench.ipopt_solver import IpoptReference

ROOT = Path(__file__).resolve().parent.parent


def test_ipopt_solves_the_reference_problem_built_once() -> None:
    """One solver, many instances: its optimum is the SLSQP reference's (or better), its
    cost is the reference cost of its own profile, and (1a)-(1b) hold."""
    settings = MpcSettings()
    ipopt = IpoptReference(settings)
    for inst in random_instances(3, 12, settings.horizon, settings.limits):
        args = inst.args()
        ours = ipopt.solve(*args)
        ref = solve_reference(*args, settings)
        assert ours.success, ours.status
        assert ours.cost == pytest.approx(reference_cost(ours.profile, *args, settings), rel=1e-9)
        assert ours.cost <= ref.cost * (1 + 1e-6) + 1e-12
        assert settings.limits.violation(ours.profile, inst.u_prev) <= 1e-7


def test_ipopt_would_see_a_wrong_model() -> None:
    """The graph is the problem's: a solver built with other weights finds another
    optimum (so agreement above is not a coincidence of loose tolerances)."""
    settings = MpcSettings()
    inst = random_instances(5, 1, settings.horizon, settings.limits)[0]
    right = IpoptReference(settings).solve(*inst.args())
    w = settings.weights
    other = MpcSettings(weights=type(w)(**{**w.__dict__, "rho_y": w.rho_y * 5}))
    wrong = IpoptReference(other).solve(*inst.args())
    assert np.abs(right.profile - wrong.profile).max() > 1e-4


def test_bench_mpc_reports_ipopt_and_rti(tmp_path: Path) -> None:
    for extra in ([], ["--iterations", "1"]):
        out = tmp_path / f"mpc{len(extra)}.json"
        args = ["bench", "mpc", "--instances", "4", "--repeats", "1", "--samples", "4"]
        assert main([*args, *extra, "--json", str(out)]) == 0
        report = json.loads(out.read_text())
        ip = report["ipopt"]
        assert ip is not None
        assert ip["median_ms"] > 0
        assert ip["failed"] == 0
        assert report["sets"]["random"]["ipopt"]["speedup_median"] > 0
        assert report["settings"]["max_iterations"] == (1 if extra else 10)
    rti = json.loads((tmp_path / "mpc2.json").read_text())
    assert rti["controller"]["mean_iterations"] == 1.0


def test_bench_rti_runs_both_modes(tmp_path: Path) -> None:
    out = tmp_path / "rti.json"
    paper = str(ROOT / "configs" / "paper.yaml")
    assert main(["bench", "rti", "--configs", paper, "--seeds", "1", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    modes = {e["mode"]: e for e in report["table"]}
    assert set(modes) == {"converged", "rti"}
    assert all(e["runs"] == 1 for e in modes.values())
    assert modes["rti"]["constraint_violations"] == 0
    assert modes["rti"]["formation_rms_error"] is not None
    # the two modes are different controllers: their records differ
    rows = {r["mode"]: r for r in report["rows"]}
    assert rows["rti"]["formation_rms_error"] != rows["converged"]["formation_rms_error"]
