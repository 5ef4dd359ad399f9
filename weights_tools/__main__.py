"""``python -m weights_tools``."""

from weights_tools.cli import main

if __name__ == "__main__":
    main()
