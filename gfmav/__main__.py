import sys

if sys.argv[1:2] == ["agent"]:
    # before anything heavy is imported: an agent's start-up is computation, not its loop
    # (gfmav.runtime.priority.start_unraised); it raises its priority when it flies
    from gfmav.runtime.priority import start_unraised

    start_unraised()

from gfmav.cli import main  # noqa: E402

sys.exit(main())
