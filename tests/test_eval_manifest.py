"""The demo manifest's environment record: what decides a fixed-step run's floats besides its seed."""

import os

import numpy as np
import torch

from cover.eval.manifest import ENVIRONMENT_PACKAGES, environment, environment_differences


def test_environment_names_the_installed_versions_and_this_cpu():
    env = environment()
    assert set(env["packages"]) == set(ENVIRONMENT_PACKAGES)
    # the installed distributions' metadata against the imported modules' own version strings
    assert env["packages"]["torch"] == torch.__version__
    assert env["packages"]["numpy"] == np.__version__
    assert env["cpu_count"] == os.cpu_count()
    assert env["torch_cpu_capability"] in {"DEFAULT", "NO AVX", "AVX2", "AVX512", "ZVECTOR", "VSX", "SVE256"}
    if os.path.exists("/proc/cpuinfo"):
        assert env["cpu"] != "unknown"


def test_environment_differences_name_each_changed_key_and_package():
    a = {"python": "3.11.7", "cpu": "AMD EPYC", "packages": {"torch": "2.13.0", "mujoco": "3.3.0", "numpy": "1.26.4"}}
    b = {"python": "3.11.7", "cpu": "Intel Xeon", "packages": {"torch": "2.13.0", "mujoco": "4.2.0", "numpy": "1.26.4"}}
    assert environment_differences(a, b) == ["cpu: AMD EPYC -> Intel Xeon", "mujoco: 3.3.0 -> 4.2.0"]
    assert environment_differences(a, dict(a)) == []
    # a package only one run had installed
    c = {**a, "packages": {**a["packages"], "mani-skill": "3.0.1"}}
    assert environment_differences(a, c) == ["mani-skill: None -> 3.0.1"]
