# The whole suite on a hosted Linux runner with a virtual SocketCAN bus, so that the vcan0 tests
# (skipped where the kernel has no SocketCAN, as on the machine `.ci/run` uses) run too; then the
# slow tests (plain install into a fresh venv, read-only import, the paper's whole command).
# The dask extra is installed: the sweep's LocalCluster test runs (CI is set, so it does not skip).
name: tests with vcan0
on: [push, pull_request]
jobs:
  test:
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: create vcan0
        run: |
          sudo apt-get update
          sudo apt-get install -y linux-modules-extra-$(uname -r)
          sudo modprobe vcan
          sudo ip link add dev vcan0 type vcan
          sudo ip link set up vcan0
      - name: install
        run: pip install -e ".[dev,dask]"
      - name: the whole suite
        run: pytest -rs
      - name: the slow tests
        run: pytest -rs -m slow
      - name: the vcan0 tests ran, none skipped
        run: |
          pytest -rs tests/test_vcan.py | tee vcan.txt
          ! grep -q SKIPPED vcan.txt
