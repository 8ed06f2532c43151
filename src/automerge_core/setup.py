from setuptools import find_packages, setup

setup(
    name="automerge_core",
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={"automerge_core": ["py.typed", "descriptor/weights/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/automerge_core"]),
        ("share/automerge_core", ["package.xml"]),
    ],
    # Every import of the package, by distribution name; lower bounds only (requirements.lock pins
    # the tested set). Imports that load only for an optional job are extras.
    install_requires=[
        "numpy>=2.0",
        "scipy>=1.11",
        "PyYAML>=6.0",  # config files, link keys
        "rosbags>=0.10",  # rosbag2 input and output (Stores.ROS2_JAZZY)
        "gtsam>=4.2",  # server back-end
        "kiss-icp>=1.0",  # agent odometry
        "matplotlib>=3.7",  # merge outputs' plots/ (default on)
        "tqdm>=4.60",
        "foxglove-sdk>=0.30",  # results.mcap and the live view (automerge_core.view)
        "zstandard>=0.22",  # the compact wire format's geometry (automerge_core.link.wire)
    ],
    extras_require={
        # the network descriptors ("fused", "point", "projection"), `automerge train`, `automerge eval-place`
        "network": ["torch>=2.1"],
        # the simulator's LiDAR ray casting (`automerge sim`, `automerge demo`); the CPU build, as locked
        "sim": ["open3d-cpu>=0.18"],
    },
    zip_safe=False,
)
