<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>arm2dof_mpc</name>
  <version>0.1.0</version>
  <description>
    Nonlinear model predictive control (CasADi + IPOPT) that swings a fully actuated two-link
    arm from hanging down to inverted past two round objects, with an EKF on noisy measurements.
  </description>
  <maintainer email="arm2dof-mpc@example.com">arm2dof_mpc maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <!-- pip keys (rosdistro rosdep/python.yaml): not packaged for apt; rosdep installs them
       with pip (on Ubuntu Noble: PIP_BREAK_SYSTEM_PACKAGES=1 rosdep install ...) -->
  <exec_depend>casadi-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <!-- optional: MuJoCo for plant_engine: mujoco (rosdistro key, pip package mujoco); rosdep
       installs it only when asked: ARM2DOF_MUJOCO=1 rosdep install ... (the condition is false
       while the variable is unset, and rosdep then skips the key) -->
  <exec_depend condition="$ARM2DOF_MUJOCO == 1">python3-mujoco-pip</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <!-- the suite on two worker processes (test/conftest.py); without it, in one process -->
  <test_depend>python3-pytest-xdist</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
