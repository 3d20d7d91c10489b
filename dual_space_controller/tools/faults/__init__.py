# mypy: allow-untyped-calls
"""``faults``: the fault-injection suite on the ROS 2 graph, and the table of what the graph survived.

    python -m dual_space_controller.tools.faults --out out/faults [--case NAME ...] [--domain-id N] [--list]

Every case is a function in :data:`CASES` (the same list ``test/test_faults_ros.py`` runs): it starts the
graph, injects one fault, and returns a :class:`CaseResult` with its checks (what must hold, each with the
measured value) and its figures (recovery time, peak error, peak torque, messages rejected). The command
runs the cases in order, each on a ROS domain of its own (``--domain-id`` + its index; default the
environment's ``ROS_DOMAIN_ID``), prints one line per case, and writes ``OUT/faults.md`` (the table for the
README), ``OUT/faults.json`` (every check and figure) and each case's node logs under ``OUT/<case>/``. Exit
status 0 when every check of every case held, 1 otherwise.

Cases (details in each function's docstring):

- lockstep (deterministic, the three nodes in one process; each equals the offline loop with the same fault
  exactly): camera dropout of 0.1 s and 0.5 s while tracking the ellipse, 20 ms camera latency without and with
  compensation, PSD noise;
- realtime (three node processes, wall clock): the camera SIGKILLed and restarted, the controller SIGKILLed
  (the plant's watchdog stops the arm) and restarted (it converges again), a rogue publisher flooding every
  input topic with malformed and out-of-range messages;
- parameters: a garbage parameter file for each node, every parameter of every node wrong in turn at
  start-up (exit status 1, the parameter named) and at run time (refused).

Common checks of every case that runs nodes: no node raised (no ``Traceback`` in a node log, no exception
in-process), and the torque applied by the plant never exceeded its ``torque_limit``. Realtime cases stop
every process they started (SIGINT, SIGTERM, SIGKILL), also on failure.

The package, one module per kind of case: ``base`` (the bounds and their reasons, results), ``lockstep``,
``realtime_graph`` (the realtime cases' graph and helpers), ``restarts`` (processes killed and restarted),
``intruders`` (the rogue and the stranger publisher, and their processes), ``params`` (parameter files),
``suite`` (the case list, the table, the command line).
"""

from __future__ import annotations

from dual_space_controller.tools.faults.base import CaseResult, Check, FaultCase
from dual_space_controller.tools.faults.intruders import rogue_messages
from dual_space_controller.tools.faults.params import node_tables, wrong_value, wrong_values
from dual_space_controller.tools.faults.suite import CASE_BY_NAME, CASES, main, run_case, table_markdown

__all__ = ['CASES', 'CASE_BY_NAME', 'CaseResult', 'Check', 'FaultCase', 'main', 'node_tables', 'rogue_messages',
           'run_case', 'table_markdown', 'wrong_value', 'wrong_values']
