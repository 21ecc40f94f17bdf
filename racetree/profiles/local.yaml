# A service on this machine with wall time, for trying trees against live Zenoh input by hand:
# it listens on 7447, so `zenoh --mode client --connect tcp/127.0.0.1:7447 ...` and
# `racetree goal` / `racetree status` reach it directly.
name: local
zenoh:
  mode: router
  listen: [tcp/127.0.0.1:7447]
clock: wall
rates:
  tick_hz: 20
