"""Packaging details pyproject.toml cannot say: the shipped models travel as package data.

``models/`` (the shipped ONNX depth model and its card) is installed as
``dchm/shipped_models``, so a non-editable install finds it wherever it runs
(:data:`dchm.models.SHIPPED_MODELS_DIR`). Only the three packages are included, never
folders that happen to start with ``dchm`` (the demo's ``dchm-demo/`` output).
"""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["dchm", "dchm.*", "service", "service.*",
                                      "training", "training.*"]),
              "dchm.shipped_models"],
    package_dir={"dchm.shipped_models": "models"},
    package_data={"dchm": ["py.typed"],
                  "dchm.shipped_models": ["*.onnx", "*.json", "README.md"],
                  "service": ["static/*.html"]},  # the live page, /scenes/{id}/view
)
