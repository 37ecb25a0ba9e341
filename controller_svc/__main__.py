import sys

from controller_svc.app import main

sys.exit(main())
