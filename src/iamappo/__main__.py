from iamappo.cli import main

raise SystemExit(main())
