"""cloudvslam: realtime visual localization against a landmark database.

The package follows the data flow of a frame: ``datasets`` yield frames, ``features``
extracts ORB, ``database`` stores landmarks, ``search`` plans and ranks the 9-part
neighbourhood search, ``backends`` run the search tasks, ``localization`` turns the best
candidate into a pose, ``evaluation`` compares poses with ground truth.
"""

import logging

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())
