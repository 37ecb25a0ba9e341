import sys

from plant_svc.app import main

sys.exit(main())
