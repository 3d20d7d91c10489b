# mypy: allow-untyped-calls
"""Processes: executors, the spin loop, SCHED_FIFO priority, and ``main()`` of every node executable.

:func:`make_executor` makes ``rclpy.experimental.EventsExecutor`` (default) or a SingleThreadedExecutor.
Nodes are spun with a ``spin_once(timeout)`` loop: the EventsExecutor's own ``spin()`` keeps a core busy while
idle. :func:`run_node` is the ros2/examples pattern (init, construct, spin inside ``try``, destroy, shutdown).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
import rclpy
import rclpy.logging
from numpy.typing import NDArray
from rclpy.clock import Clock
from rclpy.clock_type import ClockType
from rclpy.duration import Duration
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import ok, try_shutdown

from dual_space_controller.core.errors import DscError
from dual_space_controller.ros.tables import EXECUTORS

Array = NDArray[np.float64]


# ---------------------------------------------------------------------------------------------------------
# Executors and main()


def steady_clock() -> Clock:
    """A steady clock for timers that must run whatever the node's time source (start-up gates)."""
    return Clock(clock_type=ClockType.STEADY_TIME)


def make_executor(kind: str = 'events', context: Any = None) -> Executor:
    """``'events'``: rclpy.experimental.EventsExecutor; ``'single'``: SingleThreadedExecutor."""
    if kind == 'events':
        from rclpy.experimental.events_executor import EventsExecutor

        return EventsExecutor(context=context)
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    raise ValueError(f'executor must be one of {EXECUTORS}, got {kind!r}')


def subscribe_with_info(node: Node, msg_type: Any, topic: str, callback: Callable[[Any, dict[str, Any]], None],
                        qos: Any, *, raw: bool = True) -> Any:
    """A subscription whose callback gets ``(message, message_info)`` with either executor.

    rclpy (Jazzy) hands a callback the MessageInfo dict (``source_timestamp``, ``received_timestamp``,
    ``publication_sequence_number``, ...) when its subscription is of ``CallbackType.WithMessageInfo``; the
    SingleThreadedExecutor then calls it with two arguments, rclpy's experimental EventsExecutor with one
    ``(message, info)`` tuple. The wrapper accepts both. ``raw``: the message is the serialized bytes.
    """
    from rclpy.subscription import Subscription

    def on_message(msg: Any, info: Any = None) -> None:
        if info is None and isinstance(msg, tuple) and len(msg) == 2:
            msg, info = msg
        callback(msg, info or {})

    sub = node.create_subscription(msg_type, topic, on_message, qos, raw=raw)
    sub._callback_type = Subscription.CallbackType.WithMessageInfo
    return sub


class RunnableNode(Protocol):
    """A node with its own main loop (``run``), e.g. the plant; others are spun until shutdown."""

    def run(self, executor: Executor) -> int:
        """Spin ``executor`` until done; return the exit status."""
        ...


#: Executor errors survived by :func:`spin_once_guarded` in this process (see there).
SPIN_ERRORS = {'count': 0}


def spin_once_guarded(executor: Executor, timeout_sec: float) -> bool:
    """``executor.spin_once(timeout)``, surviving an error raised inside the executor itself.

    rclpy's experimental EventsExecutor can raise ``RuntimeError: Unable to convert call argument ...``
    from its C++ dispatch when a peer process dies mid-message (seen when the controller was SIGKILLed while
    the plant ran at 1 kHz). A node must not crash on what arrives from the middleware: the error is counted
    in :data:`SPIN_ERRORS`, logged to stderr (first few only), and the loop goes on. Returns False then.
    """
    try:
        executor.spin_once(timeout_sec=timeout_sec)
    except RuntimeError as e:
        SPIN_ERRORS['count'] += 1
        if SPIN_ERRORS['count'] <= 5:
            print(f'executor error survived ({SPIN_ERRORS["count"]}): {e}', file=sys.stderr, flush=True)
        return False
    return True


def spin_until_shutdown(executor: Executor, *, timeout_sec: float = 0.1,
                        until: Callable[[], bool] | None = None) -> None:
    """``spin_once(timeout)`` until the context shuts down (or ``until()`` is true)."""
    ctx = executor.context
    while running(ctx) and (until is None or not until()):
        spin_once_guarded(executor, timeout_sec)


def wait_matched(executor: Executor, conditions: Callable[[], bool], timeout_sec: float,
                 poll_sec: float = 0.02) -> bool:
    """Spin until ``conditions()`` is true; False on timeout or shutdown."""
    deadline = time.monotonic() + timeout_sec
    while running(executor.context):
        if conditions():
            return True
        if time.monotonic() > deadline:
            return False
        spin_once_guarded(executor, poll_sec)
    return False


#: Environment variable a runner sets to its pid: a child node then dies with it (see :func:`run_node`).
PARENT_PID_ENV = 'DSC_PARENT_PID'


def shutting_down(executor: Executor | None) -> bool:
    """The process is being stopped (SIGINT/SIGTERM shut the context down)."""
    return executor is not None and not executor.context.ok()


#: Environment variable: a directory where each node process writes a cProfile of its loop (``<prog>.prof``).
PROFILE_ENV = 'DSC_PROFILE_DIR'


def _profiler(prog: str) -> Callable[[], None] | None:
    """Start profiling this process when ``DSC_PROFILE_DIR`` is set; returns the function that stops and dumps."""
    where = os.environ.get(PROFILE_ENV)
    if not where:
        return None
    import cProfile

    prof = cProfile.Profile()
    prof.enable()

    def stop() -> None:
        prof.disable()
        prof.dump_stats(os.path.join(where, f'{prog}.prof'))

    return stop


#: Longest wait for the readers' acknowledgements of what a node published, when it stops (s; below the
#: runner's SIGINT-to-SIGTERM time, ``tools/harness.STOP_TIMEOUT``).
FLUSH_TIMEOUT = 2.0


def flush_publishers(node: Node, timeout: float = FLUSH_TIMEOUT) -> bool:
    """Wait until every reliable reader has acknowledged everything ``node`` published (at most ``timeout`` s).

    A reliable writer that goes away takes its unacknowledged messages with it: a recorder that fell behind
    during a realtime run (starved of CPU, its receive thread descheduled) lost the end of the run when the
    nodes exited right after it (issue 9). True if everything was acknowledged.
    """
    deadline = time.monotonic() + timeout
    done = True
    for pub in list(node.publishers):
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        try:
            done = bool(pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))) and done
        except Exception:   # a publisher or context already gone: nothing more to deliver
            done = False
    return done


#: Set by a node process's SIGINT/SIGTERM handler (see :class:`_Stop`): every loop of the process ends on it as on a
#: shut-down context (:func:`running`), then :func:`run_node` flushes the publishers and stops the node.
STOP = threading.Event()


def running(context: Any) -> bool:
    """The loop of a node process goes on: its context is ok and no stop was requested (:data:`STOP`)."""
    return bool(context.ok()) and not STOP.is_set()


class _Stop:
    """SIGINT/SIGTERM of a node process: a stop request; the loops end, the publishers are flushed, the node stops.

    The first signal only sets :data:`STOP` (the loops look at it at least every 50 ms): the node's run ends as it
    would at its end (its statistics written), :func:`flush_publishers` lets the readers acknowledge what it
    published, and :func:`run_node` destroys it and shuts rclpy down (status 0). A second signal raises
    KeyboardInterrupt at once. Not rclpy's own handler (``SignalHandlerOptions.ALL``): it shuts the context down
    first, after which no writer can finish delivering. Tried and dropped, because they hung nodes until
    SIGKILL under load: shutting rclpy down from the handler (in the main thread, inside whatever rclpy call it
    interrupted), from a thread while the loop was inside rclpy, and raising KeyboardInterrupt from the handler
    after flushing (inside a callback of the EventsExecutor's C++ dispatch it came back as a RuntimeError the
    loop survives).
    """

    def __init__(self) -> None:
        self._previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}

    @staticmethod
    def _on_signal(signum: int, frame: Any) -> None:
        if STOP.is_set():
            raise KeyboardInterrupt
        STOP.set()

    def restore(self) -> None:
        """The handlers from before (a process that runs more than one node, e.g. tests)."""
        for sig, h in self._previous.items():
            with contextlib.suppress(ValueError, TypeError):
                signal.signal(sig, h)


def end_node(node: Any) -> int | None:
    """End a node that rode along with another's loop; its ``end_of_run()`` status, or None.

    ``end_of_run()`` if it has one (a recorder: its bag closed, the last messages written), else its ``close()`` if
    it has one (the stats files).
    """
    end = getattr(node, 'end_of_run', None)
    if callable(end):
        return int(end())
    closer = getattr(node, 'close', None)
    if callable(closer):
        closer()
    return None


def run_node(factory: Callable[[], Node], args: Sequence[str] | None = None, *, prog: str = '',
             executor_kind: str = 'events', companions: Sequence[Callable[[], Node]] = ()) -> int:
    """``main()`` of a node executable (ros2/examples pattern); returns the exit status.

    ``factory()`` builds the node after ``rclpy.init(args)``; its ``executor`` parameter, if it has one,
    chooses the executor (else ``executor_kind``). A node with a ``run(executor)`` method drives its own loop
    and returns the status; otherwise the node is spun until SIGINT/SIGTERM (status 0). A ConfigError (or
    another DscError) from the constructor: error log naming the parameter, the same text on stderr, status 1.

    ``companions``: factories of more nodes of the same process, built first and added to the same executor (the
    main node's loop drives their polled inputs too, :func:`~dual_space_controller.ros.polling.run_loop`),
    flushed, closed and destroyed with it (``sim_hardware``).

    Ending: SIGINT (Ctrl-C) and SIGTERM request a stop (:class:`_Stop`): the node's loop ends, the process waits
    (at most :data:`FLUSH_TIMEOUT`) until every reliable reader has acknowledged what the node published, as
    after a run that ends on its own, then rclpy's context is shut down; the loop ends, the node is destroyed and the
    status is 0, without a traceback (an rclpy error raised *because* the context went away while a publish or
    a take was under way is part of stopping, not a failure). When the environment has ``DSC_PARENT_PID``
    (set by the experiment runner), the kernel sends SIGTERM when that parent dies (PR_SET_PDEATHSIG), and a
    child whose parent is already gone exits at once: a run's processes end with it, whatever kills it.
    """
    parent = os.environ.get(PARENT_PID_ENV)
    if parent:
        from dual_space_controller.ros.realtime import die_with_parent

        if not die_with_parent(int(parent)):
            print(f'{prog or "node"}: error: the runner (pid {parent}) is gone; not starting', file=sys.stderr,
                  flush=True)
            return 1
    try:
        rclpy.init(args=list(args) if args is not None else None, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as e:   # rcl refuses the arguments (e.g. a parameter file it cannot parse)
        print(f'{prog or "node"}: error: {e}', file=sys.stderr, flush=True)
        return 1
    node: Node | None = None
    nodes: list[Node] = []
    STOP.clear()
    stop = _Stop()
    executor: Executor | None = None
    profile: Callable[[], None] | None = None
    status = 0
    try:
        try:
            for make in companions:
                nodes.append(make())
            node = factory()
            nodes.append(node)
        except DscError as e:
            rclpy.logging.get_logger(prog or 'dual_space_controller').error(str(e))
            print(f'{prog or "node"}: error: {e}', file=sys.stderr, flush=True)
            return 1
        except (KeyboardInterrupt, ExternalShutdownException):
            return 0
        except Exception:
            if ok():
                raise
            # SIGINT/SIGTERM while the node was being built: rcl refuses to create entities on the shut-down
            # context (RCLError "context is invalid"); that is a stop, not a failure.
            return 0
        if node.has_parameter('executor'):
            executor_kind = str(node.get_parameter('executor').value)
        executor = make_executor(executor_kind)
        for n in nodes:
            executor.add_node(n)
        runner = getattr(node, 'run', None)
        profile = _profiler(prog or node.get_name())
        try:
            if callable(runner):
                status = int(runner(executor))
            else:
                spin_until_shutdown(executor)
            if ok():
                for n in nodes:             # the run ended (on its own or stopped): what it published is delivered
                    flush_publishers(n)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except DscError as e:
            node.get_logger().error(str(e))
            print(f'{prog or node.get_name()}: error: {e}', file=sys.stderr, flush=True)
            status = 1
        except Exception:
            if not shutting_down(executor):
                raise
    except KeyboardInterrupt:
        pass
    finally:
        stop.restore()
        STOP.clear()          # a process that runs more nodes after this one (tests, in-process runs)
        if profile is not None:
            profile()
        for n in nodes:     # a companion's end_of_run() (a recorder's: its bag) may fail the process
            if n is not node:
                status = end_node(n) or status
            elif callable(closer := getattr(n, 'close', None)):
                closer()
        if executor is not None:
            executor.shutdown()
        for n in reversed(nodes):
            n.destroy_node()
        try_shutdown()
    return status
