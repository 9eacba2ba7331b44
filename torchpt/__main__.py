import sys

from torchpt.cli import main

sys.exit(main())
