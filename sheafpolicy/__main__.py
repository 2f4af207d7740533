import sys

from sheafpolicy.cli import main

sys.exit(main())
