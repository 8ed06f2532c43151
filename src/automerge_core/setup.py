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
    install_requires=["numpy", "scipy"],
    zip_safe=False,
)
