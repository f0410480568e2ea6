"""``python -m dilong_env.manifests``: regenerate the shipped episode manifests."""

import sys

from dilong_env.manifests import main

sys.exit(main())
