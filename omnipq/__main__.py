from omnipq.cli import main

raise SystemExit(main())
