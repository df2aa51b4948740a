import sys

from av_clpf.cli import main

sys.exit(main())
