# The software every stage runs with (snakemake --use-conda builds it; `make setup` makes the
# same environment as .venv). The package itself is installed from the checkout.
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - -e ../..
