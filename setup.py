"""ament_python build of npts_roll: works with `pip install` in a venv and with `colcon build`."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "npts_roll"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=[PACKAGE, f"{PACKAGE}.*"]),
    # The dashboard's web page (HTML, JS, CSS, the vendored uPlot and its licence) is package data.
    package_data={f"{PACKAGE}.dashboard": ["static/*"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.json")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="npts_roll maintainers",
    maintainer_email="npts-roll@example.org",
    description="Roll-plane vibration prediction for a neonatal patient transport system.",
    license="Apache-2.0",
    python_requires=">=3.11",
    entry_points={
        "console_scripts": [
            f"roll_node = {PACKAGE}.ros.node:main",
            f"npts-roll = {PACKAGE}.cli.main:main",
        ],
    },
)
