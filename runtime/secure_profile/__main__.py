"""``python -m runtime.secure_profile``: as ``teleop-secure-profile``."""

import sys

from runtime.secure_profile.command import main

sys.exit(main())
