import sys

from robotctl.cli.main import main

sys.exit(main())
