# The simulator (`racetree sim`): same keys as a car behind zenoh-bridge-ros2dds, simulated time.
name: sim
zenoh:
  mode: peer
  connect: [tcp/127.0.0.1:7447]   # racetree sim passes --connect with the port it listens on
key_style: ros2dds
clock: sim                        # tick on the simulator's `clock` key, in lockstep
rates:
  tick_hz: 50
car:
  actuation_latency_s: 0.04       # the simulated car's (sim.car.CarParams.latency_s)
limits:
  max_speed: 4.4                  # commands; 10 % over the 4 m/s set speed lets the lane follower
                                  # make up for wheels that turn slower than commanded
  max_steering: 0.34
  proposal_timeout_s: 0.25
  sensor_timeout_s: 0.5
