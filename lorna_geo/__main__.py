import sys

from lorna_geo.cli.main import main

sys.exit(main())
