"""ament_python package pcpnet_ros: `colcon build` installs executables to lib/pcpnet_ros for
`ros2 run`; a plain `pip install` gives the same entry points as console scripts."""

from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "pcpnet_ros"
EXECUTABLES = {
    "predictor": "pcpnet_ros.ros.predictor_node:main",
    "export_model": "pcpnet_ros.cli.export_model:main",
    "benchmark": "pcpnet_ros.cli.benchmark:main",
    "simulate": "pcpnet_ros.cli.simulate:main",
    "demo": "pcpnet_ros.cli.demo:main",
    "kitti_to_bag": "pcpnet_ros.cli.kitti_to_bag:main",
    "replay": "pcpnet_ros.cli.replay:main",
    "evaluate": "pcpnet_ros.cli.evaluate:main",
    "evaluate_semantic": "pcpnet_ros.cli.evaluate_semantic:main",
    "train": "pcpnet_ros.cli.train:main",
    "train_semantic": "pcpnet_ros.cli.train_semantic:main",
}


def _files(pattern: str) -> list[str]:
    return sorted(str(path) for path in Path().glob(pattern))


setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["py.typed", "models/*.pt", "ros/*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", [*_files("config/*.yaml"), *_files(f"{PACKAGE}/ros/*.xml")]),
        (f"share/{PACKAGE}/rviz", _files("rviz/*.rviz")),
        (f"share/{PACKAGE}/launch", _files("launch/*.launch.py")),
    ],
    python_requires=">=3.10",
    install_requires=[
        "numpy>=1.24",
        "scipy>=1.10",
        "pykdtree>=1.3",
        "torch>=2.4",
        "rosbags>=0.11",
        "kiss-icp>=1.2",
        "matplotlib",
        "pillow",
        "tqdm",
        "pyyaml",
    ],
    zip_safe=False,
    maintainer="pcpnet_ros maintainers",
    maintainer_email="maintainers@pcpnet-ros.invalid",
    description="PCPNet LiDAR point-cloud prediction for ROS 2 Jazzy",
    license="MIT",
    entry_points={
        "console_scripts": [f"{name} = {target}" for name, target in EXECUTABLES.items()]
    },
)
