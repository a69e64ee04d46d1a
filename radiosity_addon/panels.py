"""UI: a "Radiosity Bake" panel in Properties > Render (beside Cycles' Bake panel) with sub-panels
for each target, and per-object settings in Properties > Object."""

from __future__ import annotations

import bpy

GEOMETRY_TYPES = {'MESH', 'CURVE', 'SURFACE', 'FONT', 'META'}


class RADIOSITY_PT_bake(bpy.types.Panel):
    bl_label = "Radiosity Bake"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "render"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        props = context.scene.radiosity
        row = layout.row(align=True)
        row.scale_y = 1.4
        row.operator("radiosity.bake", icon='RENDER_STILL')
        row.operator("radiosity.clear", text="", icon='TRASH')
        col = layout.column()
        col.prop(props, "target")
        col.prop(props, "bake_type")
        col.separator()
        col.prop(props, "quality")
        col.prop(props, "solver")
        col.prop(props, "element_size")
        col.prop(props, "tolerance")


class RADIOSITY_PT_bake_images(bpy.types.Panel):
    bl_label = "Lightmaps"
    bl_parent_id = "RADIOSITY_PT_bake"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "render"

    @classmethod
    def poll(cls, context):
        return context.scene.radiosity.target == 'IMAGE_TEXTURES'

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        props = context.scene.radiosity
        col = layout.column()
        col.prop(props, "output_dir")
        col.prop(props, "pack_lightmaps")
        col.prop(props, "texels_per_meter")
        col.prop(props, "max_resolution")
        col.prop(props, "shared_atlas")
        col.prop(props, "lightmap_padding")
        col.prop(props, "lightmap_supersample")
        col.prop(props, "final_gather")
        col.prop(props, "lightmap_corner_detail")
        col.prop(props, "reuse_lightmap_uv")
        col.prop(props, "lightmap_preview")


class RADIOSITY_PT_bake_vertex(bpy.types.Panel):
    bl_label = "Color Attributes"
    bl_parent_id = "RADIOSITY_PT_bake"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "render"

    @classmethod
    def poll(cls, context):
        return context.scene.radiosity.target == 'VERTEX_COLORS'

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        layout.prop(context.scene.radiosity, "vertex_mode")


class RADIOSITY_PT_bake_objects(bpy.types.Panel):
    """What the next bake will do to each object, and why (``plan.bake_plan``)."""

    bl_label = "Objects"
    bl_parent_id = "RADIOSITY_PT_bake"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "render"
    bl_options = {'DEFAULT_CLOSED'}
    MAX_ROWS = 40

    def draw(self, context):
        from . import plan
        items = plan.bake_plan(context)
        col = self.layout.column(align=True)
        if not items:
            col.label(text="No visible object is included in the bake", icon='INFO')
            return
        for item in items[:self.MAX_ROWS]:
            row = col.row()
            row.label(text=f"{item.name}: {item.label}", icon=plan.ICONS[item.kind])
            sub = col.row()
            sub.scale_y = 0.7
            sub.label(text=f"    {item.reason}")
        if len(items) > self.MAX_ROWS:
            col.label(text=f"... and {len(items) - self.MAX_ROWS} more")


class RADIOSITY_PT_object(bpy.types.Panel):
    bl_label = "Radiosity"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "object"
    bl_options = {'DEFAULT_CLOSED'}

    @classmethod
    def poll(cls, context):
        ob = context.object
        return ob is not None and (ob.type in GEOMETRY_TYPES | {'LIGHT'} or ob.instance_type == 'COLLECTION')

    def draw_header(self, context):
        self.layout.prop(context.object.radiosity, "include", text="")

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        rs = context.object.radiosity
        if context.object.type == 'LIGHT':
            layout.label(text="Include in Bake (header) is the only setting of a lamp")
            return
        col = layout.column()
        col.active = rs.include
        col.prop(rs, "casts_shadows")
        col.prop(rs, "receives_light")
        col.prop(rs, "two_sided")
        col.prop(rs, "texels_per_meter")
        col.prop(rs, "lightmap")


classes = (RADIOSITY_PT_bake, RADIOSITY_PT_bake_images, RADIOSITY_PT_bake_vertex, RADIOSITY_PT_bake_objects,
           RADIOSITY_PT_object)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
