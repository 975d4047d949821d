"""box2d_sim: a Box2D simulator for differential-drive robots, with a thin ROS node.

The pure core (world, plugins, lidar, loaders, scenario) imports no rospy.
"""

import os
from pkgutil import extend_path

# catkin puts the generated `msg`/`srv` modules in devel space under this same package
# name; extending the path lets them import beside the source modules. Only real package
# folders count (the catkin package folder itself holds a msg/ folder of .msg files).
__path__ = [
    path
    for path in extend_path(__path__, __name__)
    if os.path.isfile(os.path.join(path, "__init__.py"))
]
