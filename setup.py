from glob import glob

from setuptools import find_packages, setup

package_name = "gabl_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["gabl_ros*", "gabl_core*", "training*", "bags*"]),
    package_data={"bags": ["demo/*", "demo/*/*"], "gabl_core": ["models/*", "models/*/*", "render/shaders/*.frag"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml") + glob("config/*.xml")),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="gabl_ros developers",
    description="GABL bronchoscope localization for ROS 2",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "gabl = gabl_core.cli:main",
            "localizer = gabl_ros.localizer:main",
            "replay = bags.replay:ros_main",
            "record = bags.record:ros_main",
        ],
    },
)
