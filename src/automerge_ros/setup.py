from setuptools import find_packages, setup

setup(
    name="automerge_ros",
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/automerge_ros"]),
        ("share/automerge_ros", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    entry_points={
        "console_scripts": [
            "automerge = automerge_ros.cli:main",
            "automerge_agent = automerge_ros.agent_node:main",
            "automerge_server = automerge_ros.server_node:main",
            "automerge_player = automerge_ros.player_node:main",
            "automerge_descriptor_echo = automerge_ros.echo_node:main",
            "automerge_recorder = automerge_ros.recorder_node:main",
            "automerge_fault_relay = automerge_ros.fault_relay_node:main",
            "automerge_fleet_status = automerge_ros.fleet_status_node:main",
        ]
    },
)
