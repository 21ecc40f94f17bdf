name: city_driving
doc: >
  Drive the city mission: visit the goals in order on the right-hand lane (the original team's
  three-part route: plan to the lane, follow the centerline 0.3175 m to its right, plan off it),
  stand still 5 s at each goal, then hold the car when every goal is done. An obstacle in the
  corridor along the arc the car will drive preempts everything with a safety stop; once it is
  clear the leg resumes. Stuck for 3 s in front of something that stays, the car backs up 0.6 m,
  replans and goes on, and gives up with mission_failed after 4 tries in one leg. Traffic
  rules (lights, stop signs, pedestrians) will be a Traffic branch between Safety and Mission.
root:
  type: Selector
  name: City driving
  memory: false
  children:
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
          half_width: 0.3
          margin: 0.4
          lidar_x: 0.27
          arc: path
          slow_zone: 1.0
        - type: Stop
          name: Safety stop
          priority: safety
          reason: obstacle ahead
    # A Traffic branch (stop lights, stop signs, pedestrians) slots in here, at traffic priority.
    - type: Sequence
      name: Mission
      memory: false
      children:
        - type: SelectGoal
          name: Next goal
        - type: PlanPath
          name: Plan route
          map: ../maps/city/city.yaml
          centerline: ../maps/city/lane.json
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
            - type: MarkGoalDone
              name: Goal done
    - type: Selector
      name: Idle
      memory: false
      children:
        - type: Sequence
          name: Done
          memory: false
          children:
            - type: HaveGoals
              name: Had goals
            - type: Stop
              name: Mission complete
              priority: idle
              reason: mission complete
        - type: Stop
          name: Waiting for goals
          priority: idle
          reason: waiting for goals
