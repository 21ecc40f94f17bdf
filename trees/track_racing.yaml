name: track_racing
doc: >
  Race laps on the indoor track: follow the left line of the own lane from the camera at a set
  speed and distance, count laps at the start gate and stop when they are done. An obstacle in
  the lane ahead (LiDAR corridor longer than the stopping distance) preempts everything with a
  safety stop; once the corridor is clear the race resumes.
root:
  type: Selector
  name: Track racing
  memory: false
  children:
    - type: Sequence
      name: Safety
      memory: false
      children:
        - type: ObstacleAhead
          name: Obstacle in lane ahead
          half_width: 0.3
          margin: 0.4
        - type: Stop
          name: Safety stop
          priority: safety
          reason: obstacle in the lane ahead
    - type: Selector
      name: Race
      memory: false
      children:
        - type: Sequence
          name: Finished
          memory: false
          children:
            - type: CountLaps
              name: Laps done
              laps: 3
              source: odom
            - type: Stop
              name: Stop after the laps
              reason: laps done
        - type: FollowLane
          name: Follow lane
          speed: 4.0
          offset: 0.3
          hold: 0.3
          stop_after: 1.0
    - type: Stop
      name: Idle
      priority: idle
      reason: idle
