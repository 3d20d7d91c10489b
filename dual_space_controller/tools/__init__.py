"""Hosts and studies on top of the core and the ROS adapters.

Offline loop, experiment, reports, re-runs, sweeps, the fault suite.
"""
