"""Protocol conformance suite: checks any live plant against docs/protocol.md.

The suite joins the network as a controller (it needs the controller's identity where
access control is on, docs/security.md) and exercises one plant: the rig description
(section 3.3), frames and their units (3.1), sequence numbers, duplicates, stale
commands and new command streams (3, 4), validation and rejection with the status
counters (3.4, 5), clamping (5), the watchdog (4, free-run safe state or lockstep
``waiting``), liveliness (2) and the timing mode (4). It works on the emulator, on a
hardware driver behind ``powerbeam plant``, or on a plant written in another language.

Run it against an idle plant: no other controller may command it meanwhile. It ends by
sending the safe command, so the plant is left as a fresh controller would find it.
"""

from __future__ import annotations

from protocol import keys
from protocol.conformance.freerun import FreerunChecks
from protocol.conformance.lockstep import LockstepChecks
from protocol.conformance.probe import CheckResult, SeenFrame, _Abort, _Probe
from protocol.session import TransportConfig

__all__ = ["CheckResult", "SeenFrame", "format_results", "run_conformance"]


class _Suite(LockstepChecks, FreerunChecks):
    """The whole suite: common checks plus both timing modes' (the plant's mode picks which run)."""


def run_conformance(rig: str, transport: TransportConfig, *, timeout_s: float = 5.0, quiet_s: float = 0.5,
                    watchdog_s: float | None = None) -> list[CheckResult]:
    """Run the conformance suite against the live plant of ``rig``; one :class:`CheckResult` per check.

    ``timeout_s`` bounds every wait for a reply or frame; ``quiet_s`` is how long "no frame"
    is watched for; ``watchdog_s`` is the plant's watchdog time (default: 1 s in lockstep,
    5 frame periods in free-run, the plant service's defaults). A failure that makes the
    remaining checks meaningless (no plant, undecodable frames) ends the run early.
    """
    keys.check_name("rig", rig)
    try:
        probe = _Probe(rig, transport, timeout_s)
    except Exception as exc:  # a transport the suite cannot open is a failed run, reported like the others
        return [CheckResult("session", False, str(exc))]
    suite = _Suite(probe, rig, quiet_s, watchdog_s)
    try:
        suite.check_liveliness()
        suite.check_info()
        suite.check_status()
        if suite.freerun:
            suite.run_freerun()
        else:
            suite.run_lockstep()
    except _Abort:
        suite.results.append(CheckResult("remaining checks", False, "not run: a check above failed"))
    except Exception as exc:  # a plant that breaks the suite itself fails it, with the reason
        suite.results.append(CheckResult("suite", False, f"stopped by {type(exc).__name__}: {exc}"))
    finally:
        try:
            suite.leave_safe()
        finally:
            probe.close()
    return suite.results


def format_results(results: list[CheckResult], rig: str | None = None) -> str:
    """One line per check, PASS or FAIL, then the tally."""
    lines = [f"conformance of rig {rig!r}:"] if rig else []
    width = max((len(r.name) for r in results), default=0)
    for r in results:
        lines.append(f"  {'PASS' if r.passed else 'FAIL'}  {r.name:{width}s}  {r.detail}")
    failed = sum(not r.passed for r in results)
    lines.append(f"{len(results) - failed}/{len(results)} checks passed" + (f", {failed} FAILED" if failed else ""))
    return "\n".join(lines)
