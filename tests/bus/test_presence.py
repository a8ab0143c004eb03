from gfmav.bus.presence import PresenceWatcher, declare_presence

MISSION = "t3"


def test_presence_appears_and_disappears_with_the_token(mesh):
    a, b = mesh(2)
    with PresenceWatcher(a, MISSION) as watcher:
        assert watcher.alive() == set()
        token = declare_presence(b, MISSION, "f1")
        assert watcher.wait_for(lambda alive: alive == {"f1"}, timeout_s=5.0)
        token.undeclare()
        assert watcher.wait_for(lambda alive: alive == set(), timeout_s=5.0)


def test_presence_disappears_when_the_agents_session_closes(mesh):
    a, b = mesh(2)
    with PresenceWatcher(a, MISSION) as watcher:
        tokens = [declare_presence(b, MISSION, "f1"), declare_presence(a, MISSION, "l0")]
        assert watcher.wait_for(lambda alive: alive == {"f1", "l0"}, timeout_s=5.0)
        b.close()
        assert watcher.wait_for(lambda alive: alive == {"l0"}, timeout_s=5.0)
        del tokens


def test_agents_present_before_the_watcher_are_reported(mesh):
    a, b = mesh(2)
    with declare_presence(b, MISSION, "f1"), declare_presence(b, MISSION, "f2"):
        with PresenceWatcher(b, MISSION) as local:
            # A local watcher sees the tokens at once, so they are declared by now.
            assert local.wait_for(lambda alive: alive == {"f1", "f2"}, timeout_s=5.0)
        with PresenceWatcher(a, MISSION) as watcher:
            assert watcher.wait_for(lambda alive: alive == {"f1", "f2"}, timeout_s=5.0)
    # Leaving the with-block undeclares the tokens.
    with PresenceWatcher(a, MISSION) as watcher:
        assert watcher.wait_for(lambda alive: alive == set(), timeout_s=5.0)


def test_other_missions_are_not_reported(mesh):
    a, b = mesh(2)
    with PresenceWatcher(a, MISSION) as watcher, declare_presence(b, "other", "f1"):
        with declare_presence(b, MISSION, "f2"):
            assert watcher.wait_for(lambda alive: "f2" in alive, timeout_s=5.0)
            assert watcher.alive() == {"f2"}


def test_wait_for_gives_up_at_its_deadline(mesh):
    (a,) = mesh(1)
    with PresenceWatcher(a, MISSION) as watcher:
        assert watcher.wait_for(lambda alive: "ghost" in alive, timeout_s=0.05) is False


def test_presence_of_a_restarted_agent_is_seen_again(mesh):
    a, b = mesh(2)
    with PresenceWatcher(a, MISSION) as watcher:
        for _ in range(3):
            with declare_presence(b, MISSION, "f1"):
                assert watcher.wait_for(lambda alive: alive == {"f1"}, timeout_s=5.0)
            assert watcher.wait_for(lambda alive: alive == set(), timeout_s=5.0)


def test_dropping_the_token_withdraws_presence(mesh):
    a, b = mesh(2)
    with PresenceWatcher(a, MISSION) as watcher:
        token = declare_presence(b, MISSION, "f1")
        assert watcher.wait_for(lambda alive: alive == {"f1"}, timeout_s=5.0)
        del token
        assert watcher.wait_for(lambda alive: alive == set(), timeout_s=5.0)
