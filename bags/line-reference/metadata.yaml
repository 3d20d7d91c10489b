rosbag2_bagfile_information:
  version: 9
  storage_identifier: mcap
  duration:
    nanoseconds: 12726136097
  starting_time:
    nanoseconds_since_epoch: 1797418811968075383
  message_count: 35014
  topics_with_message_count:
    - topic_metadata:
        name: /joint_states
        type: sensor_msgs/msg/JointState
        serialization_format: cdr
        offered_qos_profiles:
          - history: unknown
            depth: 0
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
      message_count: 5002
    - topic_metadata:
        name: /scara_plant/marker_position
        type: geometry_msgs/msg/PointStamped
        serialization_format: cdr
        offered_qos_profiles:
          - history: unknown
            depth: 0
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897
      message_count: 5002
    - topic_metadata:
        name: /psd_camera/image_points
        type: geometry_msgs/msg/PoseArray
        serialization_format: cdr
        offered_qos_profiles:
          - history: unknown
            depth: 0
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0
      message_count: 5002
    - topic_metadata:
        name: /clock
        type: rosgraph_msgs/msg/Clock
        serialization_format: cdr
        offered_qos_profiles:
          - history: unknown
            depth: 0
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564
      message_count: 5002
    - topic_metadata:
        name: /effort_controller/commands
        type: std_msgs/msg/Float64MultiArray
        serialization_format: cdr
        offered_qos_profiles:
          - history: unknown
            depth: 0
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f
      message_count: 5002
    - topic_metadata:
        name: /controller/controller_state
        type: sensor_msgs/msg/JointState
        serialization_format: cdr
        offered_qos_profiles:
          - history: unknown
            depth: 0
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
      message_count: 5002
    - topic_metadata:
        name: /controller/desired_image_points
        type: geometry_msgs/msg/PoseArray
        serialization_format: cdr
        offered_qos_profiles:
          - history: unknown
            depth: 0
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false
        type_description_hash: RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0
      message_count: 5002
  compression_format: ''
  compression_mode: ''
  relative_file_paths:
    - line-reference_0.mcap
  files:
    - path: line-reference_0.mcap
      starting_time:
        nanoseconds_since_epoch: 1797418811968075383
      duration:
        nanoseconds: 12726136097
      message_count: 35014
  custom_data:
    recorder.received./joint_states: '5002'
    recorder.written./joint_states: '5002'
    recorder.received./scara_plant/marker_position: '5002'
    recorder.written./scara_plant/marker_position: '5002'
    recorder.received./psd_camera/image_points: '5002'
    recorder.written./psd_camera/image_points: '5002'
    recorder.received./clock: '5002'
    recorder.written./clock: '5002'
    recorder.received./effort_controller/commands: '5002'
    recorder.written./effort_controller/commands: '5002'
    recorder.received./controller/controller_state: '5002'
    recorder.written./controller/controller_state: '5002'
    recorder.received./controller/desired_image_points: '5002'
    recorder.written./controller/desired_image_points: '5002'
    recorder.node: /recorder
    dual_space_controller.meta: '{"scenario":"line","files":["/work/wt/mcore/config/scara_plant.yaml","/work/wt/mcore/config/psd_camera.yaml","/work/wt/mcore/config/controller.yaml","/work/wt/mcore/config/scenarios/line.yaml"],"controller_type":"dual_space","trajectory":"line","dt":0.001,"parameterization":"planar_2link","image_region":{"x_hL":[-0.635],"x_hR":[-0.505],"x_vB":[0.625],"x_vT":[0.755]},"cartesian_region":{"center":[0.42,0.18],"half_width":[0.045,0.045]},"fov":{"h_min":[-0.635],"h_max":[-0.505],"v_min":[0.625],"v_max":[0.755]},"true_camera":{"model":["affine"],"beta":[1.0],"phi":[0.3490658503988659],"r_o":[0.42,0.18],"x_o":[-0.57,0.69],"focal":[1.0,-1.0],"principal_point":[-0.57,0.69],"position":[0.42,0.18,1.0],"rpy":[3.141592653589793,0.0,-0.3490658503988659],"marker_height":[0.0]},"theta_true":[0.4275,0.06,0.105],"theta_hat0":[0.25,0.09,0.06],"mode":"lockstep","plant_params":{"urdf_file":"scara.urdf","joint_names":["joint1","joint2"],"end_effector_frame":"tool","initial_position":[0.0,1.7453292519943295],"initial_velocity":[0.0,0.0],"control_period":0.001,"integrator_substeps":1,"torque_limit":[20.0,10.0],"viscous_friction":[0.0,0.0]},"camera_params":{"model":["affine"],"beta":[1.0],"phi":[0.3490658503988659],"r_o":[0.42,0.18],"x_o":[-0.57,0.69],"focal":[1.0,-1.0],"principal_point":[-0.57,0.69],"position":[0.42,0.18,1.0],"rpy":[3.141592653589793,0.0,-0.3490658503988659],"marker_height":[0.0],"fov.h_min":[-0.635],"fov.h_max":[-0.505],"fov.v_min":[0.625],"fov.v_max":[0.755],"noise_std":0.0,"seed":0,"frame_rate":1000.0,"latency":0.0}}'
    dual_space_controller.core.config: '{"urdf_file":"scara.urdf","joint_names":["joint1","joint2"],"end_effector_frame":"tool","control_period":0.001,"controller_type":"dual_space","kinematic_scale":1.0,"cartesian_tracking.lambda":10.0,"cartesian_tracking.stiffness":500.0,"image_region.x_hL":[-0.635],"image_region.x_hR":[-0.505],"image_region.x_vB":[0.625],"image_region.x_vT":[0.755],"image_region.N_h":20,"image_region.N_l":2,"image_region.a_h":0.002,"image_region.a_l":0.1,"cartesian_region.center":[0.42,0.18],"cartesian_region.half_width":[0.045,0.045],"gains.k_p":50.0,"gains.alpha_x":0.2,"gains.alpha_r":0.0001,"gains.K_v":[8.0,3.0],"torque_limit":[],"adaptation.parameterization":"planar_2link","adaptation.theta_hat0":[0.25,0.09,0.06],"adaptation.initial_scale":1.0,"adaptation.L_d":[0.5,0.5,0.5],"adaptation.enabled":true,"adaptation.theta_min":[],"adaptation.theta_max":[],"adaptation.keep_inertia_positive":true,"singularity.sigma_threshold":0.02,"singularity.damping_max":0.02,"image_timeout":0.1,"latency_compensation":false,"encoder_history":0.25,"trajectory.type":"line","trajectory.k":1.0,"trajectory.origin":[-0.55,0.71],"trajectory.velocity":[-0.002,-0.002],"trajectory.center":[-0.57,0.69],"trajectory.amplitude":[0.026,0.028],"trajectory.omega":12.0,"trajectory.phase":3.141592653589793,"trajectory.horizon":20.0,"camera.model":["affine"],"camera.beta":[1.0],"camera.phi":[0.3490658503988659],"camera.r_o":[0.42,0.18],"camera.x_o":[-0.57,0.69],"camera.focal":[1.0,-1.0],"camera.principal_point":[-0.57,0.69],"camera.position":[0.42,0.18,1.0],"camera.rpy":[3.141592653589793,0.0,-0.3490658503988659],"camera.marker_height":[0.0]}'
  ros_distro: jazzy
