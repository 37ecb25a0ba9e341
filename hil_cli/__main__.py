import sys

from hil_cli.main import main

sys.exit(main())
