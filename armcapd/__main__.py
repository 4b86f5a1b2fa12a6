from armcapd.cli import main

raise SystemExit(main())
