# Used by catkin_python_setup(); not meant for pip.
from catkin_pkg.python_setup import generate_distutils_setup
from setuptools import setup

setup(**generate_distutils_setup(packages=["drl_local_planner"], package_dir={"": "src"}))
