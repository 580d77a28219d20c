cmake_minimum_required(VERSION 3.8)
project(safemargin)

# The safemargin ROS 2 package: the node's interfaces (rosidl) and, when built from the
# repository (colcon build --base-paths path/to/safemargin/msg), the node itself, installed
# where `ros2 run safemargin safemargin_node` and launch files find it (lib/safemargin), with
# its launch file and configuration (share/safemargin/{launch,config}).

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)
find_package(action_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/MarginRisk.msg"
  "msg/Status.msg"
  "msg/ToolClearance.msg"
  "msg/SwabConvergence.msg"
  "srv/ComputeMargin.srv"
  "action/ComputeMargin.action"
  DEPENDENCIES std_msgs action_msgs
)

set(SAFEMARGIN_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/..")
option(SAFEMARGIN_INSTALL_NODE "Install the safemargin_node executable (built by cargo)" ON)
set(SAFEMARGIN_NODE_BINARY "" CACHE FILEPATH
  "A safemargin_node built already (e.g. target/release/safemargin_node); empty: cargo builds it")
if(EXISTS "${SAFEMARGIN_ROOT}/Cargo.toml")
  install(FILES "${SAFEMARGIN_ROOT}/launch_scripts/safemargin.launch.xml" DESTINATION share/${PROJECT_NAME}/launch)
  install(FILES
    "${SAFEMARGIN_ROOT}/config/node.yaml"
    "${SAFEMARGIN_ROOT}/config/node_advanced.yaml"
    "${SAFEMARGIN_ROOT}/config/safemargin.rviz"
    "${SAFEMARGIN_ROOT}/config/fastdds_console.xml"
    DESTINATION share/${PROJECT_NAME}/config)
endif()
if(SAFEMARGIN_INSTALL_NODE AND EXISTS "${SAFEMARGIN_ROOT}/Cargo.toml")
  if(SAFEMARGIN_NODE_BINARY)
    set(node_binary "${SAFEMARGIN_NODE_BINARY}")
  else()
    find_program(CARGO cargo)
    if(NOT CARGO)
      message(FATAL_ERROR "building safemargin_node needs cargo (https://rustup.rs), or pass -DSAFEMARGIN_NODE_BINARY=path/to/safemargin_node")
    endif()
    set(cargo_target "${CMAKE_CURRENT_BINARY_DIR}/cargo")
    set(node_binary "${cargo_target}/release/safemargin_node")
    add_custom_command(OUTPUT "${node_binary}"
      COMMAND "${CARGO}" build --release --locked --bin safemargin_node
              --manifest-path "${SAFEMARGIN_ROOT}/Cargo.toml" --target-dir "${cargo_target}"
      USES_TERMINAL
      COMMENT "cargo build --release --bin safemargin_node")
    add_custom_target(safemargin_node_cargo ALL DEPENDS "${node_binary}")
  endif()
  install(PROGRAMS "${node_binary}" DESTINATION lib/${PROJECT_NAME})
endif()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
