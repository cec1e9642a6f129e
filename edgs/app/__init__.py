"""From photos or a video to a splat you can look at.

sfm (edgs.scene.sfm, edgs.app.video), the whole pipeline (edgs.app.run), a browser viewer
(edgs.app.viewer, viser) and videos along camera paths (edgs.app.camera_paths,
edgs.app.render_video). Sub-commands: edgs sfm | run | view | render (edgs.app.commands).
"""
