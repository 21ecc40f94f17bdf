"""Deploying racetree to a car: bundle on the laptop, install and supervise on the car.

* :mod:`racetree.deploy.bundle` builds the bundle (wheels, release files, units, install.sh);
* :mod:`racetree.deploy.remote` carries it over ssh and runs the car-side agent;
* :mod:`racetree.deploy.agent` is that agent: install, rollback, status, start/stop;
* :mod:`racetree.deploy.units` writes and reads the systemd units;
* :mod:`racetree.deploy.supervise` runs a unit's command under a restart loop where systemd is not
  PID 1 (containers, CI), through the same ExecStart lines;
* :mod:`racetree.deploy.cli` is ``racetree deploy``.

The car's layout is in docs/deploy.md.
"""
