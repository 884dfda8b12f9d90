"""Other builds, made from the host's own: for tests that need "another machine" on any machine.

A test that invents another build must invent it relative to the build it runs on: a literal
("AVX512") is no difference at all on a host that has it. :func:`other_build` flips one field of
:func:`advgym.common.versions.build` away from whatever the host has.

Loaded as a pytest plugin, this module also fakes the host itself, so that a run on one machine sees
what a machine with another CPU would (``.ci/run`` does this for each of :data:`HOSTS`)::

    PYTHONPATH=tests python -m pytest -p fake_build --fake-host avx512 tests/test_portability.py

Only what :func:`~advgym.common.versions.build` *reports* changes, not the kernels that run. So that no
test trusts a result verified on the faked build while the real kernels run, a faked host that is not
the real one also gets a CPU model no recording names.
"""

from __future__ import annotations

from typing import Any

import pytest

from advgym.common.versions import NUMERIC_ENVIRONMENT, NUMERIC_LIBRARIES

HOSTS: dict[str, dict[str, Any]] = {
    "avx2": {"torch_capability": "AVX2", "numpy_simd": ["X86_V3"]},
    "avx512": {"torch_capability": "AVX512", "numpy_simd": ["X86_V3", "X86_V4", "AVX512_ICL", "AVX512_SPR"]},
    "generic": {"torch_capability": "DEFAULT", "numpy_simd": []},
}
"""The CPUs ``--fake-host`` can pretend the host has: torch's kernel level and numpy's SIMD dispatch, as recorded."""

FIELDS = (
    "cpu.model", "cpu.machine", "cpu.torch_capability", "cpu.numpy_simd", "platform",
    *(f"environment.{name}" for name in NUMERIC_ENVIRONMENT),
    *(f"versions.{name}" for name in NUMERIC_LIBRARIES),
)  # fmt: skip
"""Every field of ``build()`` that can change an episode (``versions.advgym`` is compared by code, not here)."""


def _flip(field: str, value: Any) -> Any:
    """A value of ``field`` other than ``value`` (None: the field is unset)."""
    if field == "cpu.torch_capability":
        return "AVX2" if value == "AVX512" else "AVX512"
    if field == "cpu.numpy_simd":
        return list(value[:-1]) if value else ["X86_V3"]
    if field == "cpu.machine":
        return "aarch64" if value == "x86_64" else "x86_64"
    if field == "platform":
        return "darwin" if value == "linux" else "linux"
    if field.startswith("environment."):
        return None if value is not None else "1"
    return f"not {value}"  # the CPU model, a library version


def other_build(here: dict[str, Any], field: str) -> dict[str, Any]:
    """A copy of the build ``here`` that differs from it in ``field`` only (``"cpu.model"``, ``"versions.numpy"``)."""
    group, _, name = field.rpartition(".")
    other = {key: dict(value) if isinstance(value, dict) else value for key, value in here.items()}
    section = other[group] if group else other
    value = _flip(field, section.get(name))
    if value is None:
        del section[name]
    else:
        section[name] = value
    return other


def faked_build_fields(host: str, real_cpu: dict[str, Any]) -> dict[str, Any]:
    """The ``cpu`` fields :func:`~advgym.common.versions.build` reports on the faked ``host`` (one of :data:`HOSTS`)."""
    cpu = {**real_cpu, **HOSTS[host]}
    if cpu != real_cpu:
        cpu["model"] = f"{real_cpu['model']} (faked: {host})"
    return cpu


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--fake-host", choices=sorted(HOSTS), help="report the host's build as this CPU's (tests only)")


def pytest_configure(config: pytest.Config) -> None:
    host = config.getoption("--fake-host")
    if host is None:
        return
    from advgym.common import versions

    cpu = faked_build_fields(host, versions.build()["cpu"])
    versions._cpu_model = lambda: cpu["model"]  # type: ignore[assignment]
    versions._torch_capability = lambda: cpu["torch_capability"]  # type: ignore[assignment]
    versions._numpy_simd = lambda: list(cpu["numpy_simd"])  # type: ignore[assignment]


def pytest_report_header(config: pytest.Config) -> str | None:
    host = config.getoption("--fake-host")
    if host is None:
        return None
    from advgym.common.versions import build

    cpu = build()["cpu"]
    return f"faked host build ({host}): {cpu['model']}, torch {cpu['torch_capability']}, numpy {cpu['numpy_simd']}"
