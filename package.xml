<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>deep_speed_ins</name>
  <version>0.1.0</version>
  <description>
    Live inertial odometry for phones and handheld IMUs: a CNN speed estimator (Cortes, Solin and
    Kannala, MLSP 2018) constraining a strapdown error-state EKF with zero-velocity updates.
  </description>
  <maintainer email="maintainers@deep-speed-ins.invalid">deep_speed_ins maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-pytorch-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-safetensors-pip</exec_depend>
  <exec_depend>python3-threadpoolctl</exec_depend>
  <exec_depend>python3-numba-pip</exec_depend>
  <!-- gtsam==4.3.0 (PyPI, requirements/base.txt): the batch smoother of the evaluation tools only,
       never imported by the nodes. No rosdep key provides its Python bindings (ros-jazzy-gtsam is
       the C++ library), so it is installed with pip. -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
