import sys

from torchface.cli import main

sys.exit(main())
