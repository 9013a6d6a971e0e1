"""``python -m cloudvslam.emulation delay ...``: the delay daemon of the nfqueue shaper."""

from cloudvslam.emulation.delay import main

raise SystemExit(main())
