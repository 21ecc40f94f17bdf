name: city_driving
doc: 'Drive the city mission: record where it starts, visit the goals in order on
  the right-hand lane (the original team''s three-part route: plan to the lane, follow
  the centerline 0.3175 m to its right, plan off it; it gives way to walls, never
  onto the centerline, and its corners are drivable arcs), stand still 5 s at each
  goal, drive back to the start, then hold the car. A goal behind the car is reached
  round the centerline''s end where there is one, or after a planned reverse arc out
  of a dead end. Stuck for 3 s in front of something that stays, the car backs up
  0.6 m, replans and goes on, and gives up with mission_failed after 4 tries in one
  leg. An obstacle in the corridor along the arc the car will drive (0.2 m either
  side: the basement''s narrowest passage leaves the car 0.23 m) preempts everything
  else with a safety stop. Traffic rules come next, at traffic priority: yield to
  a person in or entering the lane, stop before a red light''s line (and an amber
  one''s when it can) and go on green, stop 0.5-1 m before a stop sign and hold 3
  s; each slows the car smoothly while the mission steers. After any preemption the
  leg resumes where the car is. A leg that cannot be planned fails the mission with
  its reason.

  '
args:
  map: ../maps/city/city.yaml
  centerline: ../maps/city/lane.json
  traffic: ../maps/city/world.yaml
root:
  type: Selector
  name: City driving
  memory: false
  children:
  - type: Localize
    name: Localize
    map: $map
    report_s: 1.0
  - type: Sequence
    name: Recovery
    memory: true
    children:
    - type: Stuck
      name: Stuck
      after_s: 3.0
      max_tries: 4
    - type: BackUp
      name: Back up
      distance: 0.6
      speed: 0.4
    - type: RequestReplan
      name: Replan
      reason: recovery after backing up
  - type: Sequence
    name: Safety
    memory: false
    children:
    - type: ObstacleAhead
      name: Obstacle ahead
      distance: 0.75
      half_width: 0.2
      margin: 0.4
      lidar_x: 0.27
      arc: path
      slow_zone: 1.0
    - type: Stop
      name: Safety stop
      priority: safety
      reason: obstacle ahead
  - type: Selector
    name: Traffic
    memory: false
    children:
    - type: StopForCrosswalk
      name: Stop for crosswalk
      traffic: $traffic
      map: $map
    - type: Sequence
      name: Pedestrians
      memory: false
      children:
      - type: Inverter
        name: Not on a crosswalk
        child:
          type: OnCrosswalk
          name: On a crosswalk
          traffic: $traffic
      - type: YieldToPedestrian
        name: Yield to pedestrian
        map: $map
    - type: StopForLight
      name: Stop for light
      traffic: $traffic
      every_frame: true
    - type: StopForSign
      name: Stop for sign
      traffic: $traffic
      hold_s: 3.0
      every_frame: true
  - type: Sequence
    name: Mission
    memory: false
    children:
    - type: RecordStart
      name: Record start
    - type: SelectGoal
      name: Next goal
    - type: PlanPath
      name: Plan route
      map: $map
      centerline: $centerline
      lane_offset: 0.3175
      car_radius: 0.3
      corner_radius: 1.2
      corner_margin: 0.15
    - type: Sequence
      name: Leg
      memory: true
      children:
      - type: FollowPath
        name: Drive to goal
        speed: 3.0
        corner_speed: 1.5
        lookahead: 0.4
        speed_gain: 0.3
        max_lookahead: 1.5
        goal_tolerance: 0.3
      - type: Wait
        name: Wait at goal
        duration: 5.0
        hold: true
        resume: true
      - type: MarkGoalDone
        name: Goal done
  - type: Selector
    name: Idle
    memory: false
    children:
    - type: MissionFailed
      name: Mission failed
    - type: Sequence
      name: Done
      memory: false
      children:
      - type: MissionComplete
        name: All legs done
      - type: Stop
        name: Mission complete
        priority: idle
        reason: mission complete
    - type: Stop
      name: Waiting for goals
      priority: idle
      reason: waiting for goals
