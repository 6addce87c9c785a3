cmake_minimum_required(VERSION 3.0.2)
project(mocomp)
find_package(catkin REQUIRED)
catkin_package()
# The node is built by cargo (`cargo install --path crates/mocomp-cli`);
# catkin installs the wrappers and launch files.
install(PROGRAMS scripts/mocomp_node scripts/mocomp_twin_node
  DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
install(DIRECTORY launch config
  DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})
