from setuptools import find_packages, setup

setup(
    name="torchrl-lamo",
    version="0.1.0",
    description="LaMo (Language Models for Motion Control) as TorchRL-native parts: "
    "a LoRA-adapted pre-trained LM Decision Transformer with an auxiliary language loss.",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    packages=find_packages(include=["torchrl_lamo", "torchrl_lamo.*"]),
    package_data={"torchrl_lamo": ["data_making/policies/*", "envs/assets/*.xml"]},
    python_requires=">=3.10",
    install_requires=[
        # torch>=2.4 so that the CPU wheel torch==2.13.0 satisfies the range.
        "torch>=2.4",
        "torchrl>=0.15",
        "tensordict>=0.15",
        "transformers>=4.46",
        "peft>=0.22",  # block-diagonal LoRA on GPT-2's Conv1D c_attn (0.19-0.21 fail: Conv1D has no out_features)
        "safetensors",
        "gguf",
        "gymnasium[mujoco]>=1.0",
        "mujoco",
        "imageio",  # gymnasium MuJoCo v5 envs import it at make()
        "minari>=0.5",
        "h5py",  # minari writes HDF5 datasets with it
        "pyyaml",  # saved run configs (config.yaml)
        "tqdm",
        "matplotlib",
        "numpy",
        "rliable>=1.2", "statsmodels", "pandas<3",  # score tables' statistics; rliable's arch<8 breaks on pandas 3
    ],
    extras_require={
        # ray[tune] and submitit so that CI runs tests/test_sweep.py through every engine.
        # ... and ale-py + OpenCV (the atari extra) so that CI runs tests/test_atari.py, gymnasium-robotics test_kitchen.py.
        # ... and pdoc (pure Python, no torch of its own) for `make docs` and tests/test_api_docs.py.
        # ... and pytest-xdist: `make test` runs the suite's files on two workers (CONTRIBUTING.md).
        "dev": ["pytest", "pytest-timeout", "pytest-xdist", "tensorboard", "ray[tune]", "submitit", "ale-py>=0.9",
                "opencv-python-headless", "gymnasium-robotics", "pdoc"],
        # The Atari tasks (docs/atari.md): ale-py ships the ROMs; OpenCV does AtariPreprocessing's resize.
        "atari": ["ale-py>=0.9", "opencv-python-headless"],
        # python -m torchrl_lamo.sweep --engine ray / --engine submitit (docs/sweeps.md)
        "ray": ["ray[tune]"],
        "submitit": ["submitit"],
        # Franka Kitchen (torchrl_lamo/Kitchen-v1, docs/kitchen.md): gymnasium-robotics' FrankaKitchen-v1.
        "kitchen": ["gymnasium-robotics"],
        # WikiText-103 for the paper preset, through Hugging Face datasets.
        "wikitext": ["datasets"],
    },
    entry_points={},
)
