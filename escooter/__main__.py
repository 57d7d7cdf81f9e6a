from escooter.cli import main

raise SystemExit(main())
