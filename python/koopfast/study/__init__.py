"""The paper's study on koopfast: `koopfast reproduce pendulum` (`reproduce.run`), the accuracy
evaluation on fresh starts (`evaluate`) and the figures (`figures`)."""
