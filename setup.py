"""ament_python setup for zipmvs_ros: works with `pip install -e .` and with `colcon build`."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "zipmvs_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    package_data={PACKAGE: ["weights/*.pt"], f"{PACKAGE}.core": ["*.json"], f"{PACKAGE}.model": ["csrc/*.cpp", "csrc/*.h"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    python_requires=">=3.10",
    # torch is installed by the Makefile (TORCH_SPEC) or by the platform (Jetson wheels),
    # never pulled from here: an unpinned torch would download a multi-GB CUDA build.
    # The ROS wheels live in requirements/ros-wheels.txt: on a robot colcon uses apt ROS.
    install_requires=[
        "numpy>=1.24",
        "opencv-python-headless>=4.8",
        "mcap>=1.1",
        "rosbags>=0.10",
        # zipmvs-train --config reads YAML; rosbags already depends on ruamel.yaml.
        "ruamel.yaml>=0.17",
        # Builds the fused CPU sweep kernel (model/csrc) through torch's C++ extension loader,
        # which needs ninja; without it (or gcc) inference runs the eager path.
        "ninja>=1.11",
    ],
    extras_require={
        # Training data: scikit-image ships real photographs used as textures; tqdm draws progress.
        "train": ["scikit-image>=0.22", "tqdm>=4.60"],
        "test": ["pytest>=7", "plyfile>=1.0", "mcap-ros2-support>=0.5"],
        # ONNX export (torch's exporter needs onnxscript) and the onnxruntime backend.
        "onnx": ["onnx>=1.17", "onnxscript>=0.5", "onnxruntime>=1.20"],
        # zipmvs-reconstruct --ray: actors, object store and scheduling across machines (docs/reconstruction.md).
        # Tested with ray 2.60.0; it pulls no torch.
        "distributed": ["ray>=2.60,<3"],
    },
    zip_safe=True,
    maintainer="zipmvs_ros team",
    maintainer_email="zipmvs@example.com",
    description="ZipMVS multi-view stereo depth for ROS 2 with compressed cost volumes.",
    license="MIT",
    entry_points={
        "console_scripts": [
            "zipmvs-demo = zipmvs_ros.tools.demo:main",
            "zipmvs-bench = zipmvs_ros.tools.bench:main",
            "zipmvs-export = zipmvs_ros.tools.export:main",
            "zipmvs-bench-node = zipmvs_ros.tools.bench_node:main",
            "zipmvs-bench-ray = zipmvs_ros.tools.bench_ray:main",
            "zipmvs-bench-train = zipmvs_ros.tools.bench_train:main",
            "zipmvs-bench-trees = zipmvs_ros.tools.bench_trees:main",
            "zipmvs-train = zipmvs_ros.tools.train:main",
            "zipmvs-record-run = zipmvs_ros.tools.record_run:main",
            "zipmvs-gpu-suite = zipmvs_ros.tools.gpu_suite:main",
            "zipmvs-plot-training = zipmvs_ros.tools.plot_training:main",
            "zipmvs-middlebury-demo = zipmvs_ros.tools.middlebury_demo:main",
            "zipmvs-eval = zipmvs_ros.tools.evaluate:main",
            "zipmvs-gds-report = zipmvs_ros.tools.gds_report:main",
            "zipmvs-precision-report = zipmvs_ros.tools.precision_report:main",
            "zipmvs-interpolate = zipmvs_ros.tools.interpolate:main",
            "zipmvs-centre-features = zipmvs_ros.tools.centre_features:main",
            "zipmvs-make-bag = zipmvs_ros.tools.make_bag:main",
            "zipmvs-replay = zipmvs_ros.tools.replay:main",
            "zipmvs-reconstruct = zipmvs_ros.tools.reconstruct:main",
            "zipmvs-node = zipmvs_ros.ros.node:main",
            "zipmvs_node = zipmvs_ros.ros.node:main",
            "zipmvs-lifecycle-node = zipmvs_ros.ros.node_lifecycle:main",
            "zipmvs_lifecycle_node = zipmvs_ros.ros.node_lifecycle:main",
        ],
    },
)
