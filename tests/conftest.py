"""Test tiers: markers that ``make test-fast`` leaves out (``make test`` runs every test).

- ``server``: starts ``slprnet serve`` processes (HTTP / gRPC on loopback);
- ``sim``: runs pybullet (scene generation, the UR5 demo) or builds data with it;
- ``slow``: long end-to-end checks (training, installing the SDK into a fresh environment), marked in the
  test files themselves.

A test is marked ``server`` when it uses one of the session fixtures that start a server, and by the file
tables below for the files that start their own processes or simulations. A new test file is in the fast
tier until it is listed here; ``pytest --durations=25`` (what ``make test`` prints) shows what to move.
"""

from __future__ import annotations

from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

# Fixtures (tests/service/conftest.py, tests/clients/conftest.py) that start a `slprnet serve` process.
SERVER_FIXTURES = frozenset({"server", "overload_server", "apikey_server", "model_server", "sdk_server"})

# Files whose tests start servers themselves or through a module fixture.
SERVER_FILES = frozenset(
    {
        "clients/test_clients_proto.py",
        "clients/test_clients_ros2.py",
        "clients/test_clients_sdk.py",
        "demo/test_demo_episode.py",
        "service/test_service_bad_input.py",
        "service/test_service_bench.py",
        "service/test_service_deadlines.py",
        "service/test_service_e2e.py",
        "service/test_service_grpc.py",
        "service/test_service_http.py",
        "service/test_service_lifecycle.py",
        "service/test_service_limits.py",
        "service/test_service_overlays.py",
        "service/test_service_processes.py",
        "service/test_service_schemathesis.py",
        "service/test_service_tls.py",
        "service/test_service_viewer.py",
        "training/test_training_fit.py",
    }
)

# Files that simulate with pybullet: scene generation (also the export tests' session fixture) and the demo.
SIM_FILES = frozenset(
    {
        "demo/test_demo_episode.py",
        "demo/test_demo_planning.py",
        "demo/test_demo_robot_stack.py",
        "evaluation/test_evaluation_calibrate_cli.py",
        "evaluation/test_evaluation_sileane_export.py",
        "export/test_export_bad_input.py",
        "export/test_export_card_triton.py",
        "export/test_export_cli.py",
        "export/test_export_parity.py",
        "network/test_network_rotation_stage.py",
        "network/test_network_segment_stage.py",
        "scenes/test_scenes_cli.py",
        "scenes/test_scenes_determinism.py",
        "scenes/test_scenes_generator.py",
        "scenes/test_scenes_shard.py",
        "scenes/test_scenes_sileane.py",
        "training/test_train_smoke.py",
        "training/test_training_fit.py",
    }
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        try:
            rel = item.path.resolve().relative_to(TESTS).as_posix()
        except ValueError:
            continue
        if rel in SERVER_FILES or SERVER_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.server)
        if rel in SIM_FILES:
            item.add_marker(pytest.mark.sim)
