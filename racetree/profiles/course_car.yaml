# The course car (MIT RSS / F1TENTH style): ROS 2 drivers on DDS behind zenohd with the ros2dds
# plugin (or zenoh-bridge-ros2dds) running on the car. Keys are the ROS names without the leading
# slash; the drive command goes to the navigation input of the Ackermann mux, safety stops to its
# highest-priority safety input. See docs/keys.md, "Car profiles and key styles".
name: course_car
zenoh:
  mode: client
  connect: [tcp/192.168.1.2:7447]   # the bridge on the car; `racetree run --connect EP` overrides
key_style: ros2dds                  # rmw_zenoh if the car's nodes run RMW_IMPLEMENTATION=rmw_zenoh_cpp
ros_domain: 0                       # only used by rmw_zenoh
keys:
  scan: scan                                  # sensor_msgs/LaserScan from the LiDAR driver (40 Hz)
  image: zed/zed_node/rgb/image_rect_color    # sensor_msgs/Image from the ZED wrapper
  odom: vesc/odom                             # nav_msgs/Odometry from vesc_to_odom
  pose: pf/pose/odom                          # nav_msgs/Odometry from the particle filter
  drive: vesc/input/navigation                # ackermann_msgs/AckermannDriveStamped -> mux, navigation priority
  safety: vesc/low_level/input/safety         # ackermann_msgs/AckermannDriveStamped -> mux, safety priority
  clicked_goals: shell_points                 # geometry_msgs/PoseArray clicked in RViz
  initialpose: initialpose                    # geometry_msgs/PoseWithCovarianceStamped: RViz "2D Pose Estimate"
clock: wall
rates:
  tick_hz: 40                       # the LiDAR rate: one decision per scan
limits:
  max_speed: 2.0                    # m/s indoors on the course
  max_steering: 0.34                # rad, the car's steering servo range
  proposal_timeout_s: 0.25
  sensor_timeout_s: 0.5
  # Age samples by their header stamps too (a stream delayed past its max age is stale): only when
  # this service runs on the car itself, or its clock is synchronised with the car's (chrony, PTP).
  stamp_age: false
