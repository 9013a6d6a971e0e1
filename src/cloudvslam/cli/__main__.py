"""``python -m cloudvslam.cli``."""

from cloudvslam.cli import main

main()
