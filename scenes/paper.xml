<?xml version="1.0" encoding="utf-8"?>
<!-- The paper camera as a Mitsuba 3 scene, written by lfsim.renderers.scene.scene_xml from configs/paper.toml.
     Lengths in mm (the fields of lfsim.camera.optics.Camera); the particle field is set per
     image through traverse(). Load with lfsim.renderers.scene.load_scene(PATH), or with
     mi.load_file once lfsim.renderers.mitsuba_env.use_variant() has registered the plugins.
     tests/lfsim/test_scene.py checks it against the config. -->
<scene version="3.0.0">
    <sensor type="lfsim_plenoptic">
        <float name="focal_length_mm" value="100.0"/>
        <float name="f_number" value="4.0"/>
        <float name="magnification" value="-1.0"/>
        <float name="mla_pitch_mm" value="0.1"/>
        <float name="mla_focal_length_mm" value="0.8"/>
        <float name="mla_distance_mm" value="0.8"/>
        <float name="pixel_mm" value="0.0055"/>
        <integer name="lenses_x" value="165"/>
        <integer name="lenses_y" value="165"/>
        <integer name="pixels_x" value="3001"/>
        <integer name="pixels_y" value="3001"/>
        <sampler type="independent">
            <integer name="sample_count" value="1"/>
        </sampler>
    </sensor>
    <emitter type="lfsim_particles" id="particles"/>
</scene>
