# tf2_msgs with TFMessage only: the one type cloudvslam publishes (/tf). Built by
# scripts/build_ros2_messages.sh with the ament_cmake and rosidl wheels of the venv.
cmake_minimum_required(VERSION 3.21)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

# The message wheels' exported Python targets name the include folders of the machine that
# built them (/opt/python/...), which CMake refuses at generate time; this build takes Python's
# and NumPy's from the venv's interpreter instead (rosidl_generator_py adds them), so such
# folders are dropped.
get_directory_property(imported_targets IMPORTED_TARGETS)
foreach(target IN LISTS imported_targets)
  get_target_property(include_dirs ${target} INTERFACE_INCLUDE_DIRECTORIES)
  if(NOT include_dirs)
    continue()
  endif()
  set(existing_dirs "")
  foreach(dir IN LISTS include_dirs)
    if(dir MATCHES "^\\$<" OR EXISTS "${dir}")
      list(APPEND existing_dirs "${dir}")
    endif()
  endforeach()
  set_target_properties(${target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${existing_dirs}")
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
