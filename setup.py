"""ament_python package: the library, the node, the CLI, launch configs and the shipped weights.

Dependencies: ranges here, exact pins in requirements/*.txt (one file per role; test_install checks that
every pin satisfies its range). rclpy and the ROS messages are not listed: on a ROS machine they come
from the ROS install (apt), on a pip-only machine from requirements/ros.txt; only deep_pe_ros.ros imports
them. torch is a wide range on purpose: an installed CPU torch satisfies it, so ``pip install .`` never
replaces it with PyPI's CUDA build (install torch first from the CPU index; see docs/install.md).
"""

import re
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

package_name = "deep_pe_ros"
HERE = Path(__file__).resolve().parent
# One version source: deep_pe_ros/__init__.py (package.xml repeats it; test_install checks they agree).
version = re.search(r'^__version__ = "([^"]+)"', (HERE / package_name / "__init__.py").read_text(), re.M).group(1)

install_requires = [
    # requirements/runtime.txt: from pip on every machine
    "torch>=2.2",
    "open3d-cpu>=0.18",
    "rosbags>=0.10",       # replay, make-bag (reads and writes rosbag2 without a ROS runtime)
    "threadpoolctl>=3.1",  # numpy's BLAS on one thread while a pair registers (kernels.blas_threads)
    # requirements/runtime-rosdep.txt: from apt on a ROS machine (package.xml), from pip elsewhere.
    # Lower bounds: Ubuntu 24.04's apt versions (the core tests pass with numpy 1.26.4, scipy 1.11.4).
    "numpy>=1.26",
    "scipy>=1.11",
    "tqdm>=4.60",          # data, train, replay, bench progress bars
    "matplotlib>=3.6",     # replay, bench and loop-closure plots
]
extras_require = {
    "bench": ["kiss-matcher>=1.0"],                            # the benchmark's peer
    "slam": ["kiss-icp>=1.0", "gtsam>=4.2", "evo>=1.26"],      # deep-pe loop-closure
    "ray": ["ray>=2.9"],                                       # --workers N on many pairs
    "dev": ["pytest>=8", "hypothesis>=6.100", "ruff>=0.17", "colcon-common-extensions>=0.3"],
}

setup(
    name=package_name,
    version=version,
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={package_name: ["weights/*.pt", "weights/*.md", "weights/*.trust.json"]},
    include_package_data=True,
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/launch_configs", glob("launch_configs/*.py") + glob("launch_configs/*.yaml")
         + glob("launch_configs/*.rviz")),
        ("share/" + package_name + "/weights", glob("deep_pe_ros/weights/*")),
    ],
    python_requires=">=3.11",          # dev venv 3.11, ROS 2 Jazzy (Ubuntu 24.04) 3.12
    install_requires=install_requires,
    extras_require=extras_require,
    zip_safe=False,
    maintainer="deep_pe_ros developers",
    maintainer_email="dev@deep-pe-ros.invalid",
    description="Online point cloud registration with a learned pose evaluator (Deep-PE).",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "register_node = deep_pe_ros.ros.node:main",
            "demo_publisher = deep_pe_ros.ros.demo_publisher:main",
            "deep-pe = deep_pe_ros.tools.cli:console",
        ],
    },
)
