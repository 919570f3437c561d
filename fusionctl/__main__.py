"""``python -m fusionctl ...``: the same command line as the ``fusionctl`` script."""

from fusionctl.cli import main

if __name__ == "__main__":
    main()
