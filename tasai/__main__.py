from tasai.cli import main

raise SystemExit(main())
