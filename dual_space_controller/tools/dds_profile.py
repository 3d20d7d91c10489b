"""The Fast DDS profile of the processes a runner starts: reliable writers heartbeat every 10 ms.

Fast DDS's default heartbeat period is 3 s, and a reliable reader delivers in order: one sample lost on its way
(a lossy link across hosts; on one machine, a recorder or node whose receive thread was starved while the
writer kept publishing) holds every later one back until the next heartbeat brings the repair. Measured on
loopback (``experiment --scenario line --mode realtime --duration 5`` with two busy processes beside it, runs
alternating): with the default, two of three runs lost 16-18 % of the recorded messages and missed 23-32 % of
the command deadlines; with this profile the runs recorded every message and missed 0.9-1.4 %.
:func:`dual_space_controller.tools.harness.child_env` gives it to every child unless the environment already
names a profile (``FASTRTPS_DEFAULT_PROFILES_FILE`` / ``FASTDDS_DEFAULT_PROFILES_FILE``); across hosts
:mod:`dual_space_controller.tools.hosts` writes its own with ``--dds-heartbeat``. On a ROS 2 install, the same
file for ``ros2 run``: ``python -m dual_space_controller.tools.dds_profile > dsc_fastdds.xml`` and
``export FASTRTPS_DEFAULT_PROFILES_FILE=$PWD/dsc_fastdds.xml``.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import sys
import tempfile
from pathlib import Path

#: Heartbeat period (s) of the reliable writers (see :func:`fastdds_profile`; 0: Fast DDS's 3 s).
HEARTBEAT_PERIOD = 0.01


def fastdds_profile(heartbeat: float) -> str:
    """The Fast DDS XML profile of the run's processes: reliable writers' heartbeat every ``heartbeat`` s.

    Why: a reliable reader delivers in order, so one lost sample holds back every later one until the writer's
    next heartbeat brings the repair; Fast DDS's default heartbeat period is 3 s. Measured here with 1 % loss
    on the controller's link (``experiment --mode realtime --hosts netns --netem "delay 2ms 0.5ms loss 1%"
    --dds-heartbeat 0``): the controller stepped 1142 times in 6000 periods and never tracked (README). With a
    10 ms heartbeat and immediate NACK and repair, a loss costs about a heartbeat plus a round trip. Only timing
    fields: transports, QoS and everything else stay as rmw_fastrtps sets them.
    """
    ns = round(heartbeat * 1e9)
    sec, nsec = divmod(ns, 1_000_000_000)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="dsc_across_hosts_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>{sec}</sec><nanosec>{nsec}</nanosec></heartbeatPeriod>
      <nackResponseDelay><sec>0</sec><nanosec>0</nanosec></nackResponseDelay>
    </times>
  </data_writer>
  <data_reader profile_name="dsc_across_hosts_reader" is_default_profile="true">
    <times>
      <heartbeatResponseDelay><sec>0</sec><nanosec>0</nanosec></heartbeatResponseDelay>
    </times>
  </data_reader>
</profiles>
"""



_DEFAULT: Path | None = None


def write_profile(heartbeat: float, prefix: str = 'dsc') -> Path:
    """A new temporary file with :func:`fastdds_profile` of ``heartbeat`` (the caller removes it)."""
    fd, name = tempfile.mkstemp(prefix=f'{prefix}-fastdds-', suffix='.xml')
    with os.fdopen(fd, 'w') as f:
        f.write(fastdds_profile(heartbeat))
    return Path(name)


def default_profile_file() -> Path:
    """This process's profile file with :data:`HEARTBEAT_PERIOD` (written once, removed at exit)."""
    global _DEFAULT
    if _DEFAULT is None or not _DEFAULT.exists():
        path = _DEFAULT = write_profile(HEARTBEAT_PERIOD)
        atexit.register(lambda: path.unlink(missing_ok=True))
    return _DEFAULT


def main() -> int:
    """Print the profile (for ``ros2 run`` users: save it and point FASTRTPS_DEFAULT_PROFILES_FILE at it)."""
    with contextlib.suppress(BrokenPipeError):
        sys.stdout.write(fastdds_profile(HEARTBEAT_PERIOD))
    return 0


if __name__ == '__main__':
    sys.exit(main())
