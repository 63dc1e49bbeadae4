import sys

from propsense.cli import main

sys.exit(main())
